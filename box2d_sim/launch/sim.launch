<!-- The simulator alone, as `rosrun box2d_sim sim_node` (for users who have roslaunch).
     roslaunch box2d_sim sim.launch [world_file:=my.world.yaml] [mode:=lockstep] -->
<launch>
  <arg name="world_file" default="$(find box2d_sim)/worlds/default.world.yaml"/>
  <arg name="mode" default="free_run"/>
  <arg name="real_time_factor" default="1.0"/>
  <arg name="publish_map_odom_tf" default="true"
       doc="false: amcl or SLAM publishes map -> odom"/>
  <node pkg="box2d_sim" type="sim_node" name="sim" output="screen" required="true">
    <param name="world_file" value="$(arg world_file)"/>
    <param name="mode" value="$(arg mode)"/>
    <param name="real_time_factor" value="$(arg real_time_factor)"/>
    <param name="publish_map_odom_tf" value="$(arg publish_map_odom_tf)"/>
  </node>
</launch>
