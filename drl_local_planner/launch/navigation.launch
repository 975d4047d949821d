<!-- costmap_node + planner_node, as `rosrun` starts them (for users who have roslaunch).
     roslaunch drl_local_planner navigation.launch [planner:=dwa] [sim:=true]
       [costmap_yaml:=$(rospack find my_robot)/config/local_costmap_params.yaml] -->
<launch>
  <arg name="planner" default="d3qn" doc="d3qn, dwa, vfh or ppo"/>
  <arg name="model" default="" doc="checkpoint of a learned planner; empty = the shipped one"/>
  <arg name="sim" default="false" doc="true: start box2d_sim's sim_node as well"/>
  <arg name="costmap_yaml" default=""
       doc="a robot's costmap_2d YAML: the costmap's parameters, the planner's robot radius"/>
  <include if="$(arg sim)" file="$(find box2d_sim)/launch/sim.launch"/>
  <node pkg="drl_local_planner" type="costmap_node" name="costmap" output="screen">
    <param name="costmap_yaml" value="$(arg costmap_yaml)" unless="$(eval arg('costmap_yaml') == '')"/>
  </node>
  <node pkg="drl_local_planner" type="planner_node" name="planner" output="screen">
    <param name="planner" value="$(arg planner)"/>
    <param name="model" value="$(arg model)" unless="$(eval arg('model') == '')"/>
    <param name="costmap_yaml" value="$(arg costmap_yaml)" unless="$(eval arg('costmap_yaml') == '')"/>
  </node>
</launch>
