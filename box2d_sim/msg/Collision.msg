# One robot contact reported by the simulator during a control period.
std_msgs/Header header          # stamp: sim time of the step; frame_id: map
string robot                    # name of the robot that hit something
string[] hit                    # names of the bodies it touched (obstacle ids, walls, robots)
geometry_msgs/Point[] points    # world contact points in the map frame
