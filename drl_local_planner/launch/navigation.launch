<!-- costmap_node + planner_node, as `rosrun` starts them (for users who have roslaunch).
     roslaunch drl_local_planner navigation.launch [planner:=dwa] [sim:=true] -->
<launch>
  <arg name="planner" default="d3qn" doc="d3qn, dwa, vfh or ppo"/>
  <arg name="model" default="" doc="checkpoint of a learned planner; empty = the shipped one"/>
  <arg name="sim" default="false" doc="true: start box2d_sim's sim_node as well"/>
  <include if="$(arg sim)" file="$(find box2d_sim)/launch/sim.launch"/>
  <node pkg="drl_local_planner" type="costmap_node" name="costmap" output="screen"/>
  <node pkg="drl_local_planner" type="planner_node" name="planner" output="screen">
    <param name="planner" value="$(arg planner)"/>
    <param name="model" value="$(arg model)" unless="$(eval arg('model') == '')"/>
  </node>
</launch>
