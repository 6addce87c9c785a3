<!--
  A bench test without hardware: the twin as an OCT and a robot, and the
  compensation node, in one namespace:
    roslaunch mocomp bench.launch experiment:=paper-fig4a controller:=predictive
  The twin publishes B-scans on <ns>/oct/b_scan (remapped for both nodes),
  the robot pose and takes the velocities on the authors' topics.
  `rosnode kill /bench/mocomp` stops the loop; the twin prints the errors
  and the last command it received when roslaunch ends.
-->
<launch>
  <arg name="ns" default="bench"/>
  <arg name="experiment" default="paper-fig4a"/>
  <arg name="seed" default="1"/>
  <!-- paper or predictive; empty: the experiment's own. -->
  <arg name="controller" default=""/>
  <arg name="z_sign" default="-1"/>
  <arg name="twin_args" default=""/>
  <arg name="node_args" default=""/>
  <group ns="$(arg ns)">
    <node pkg="mocomp" type="mocomp_twin_node" name="twin" output="screen"
          args="$(arg experiment) --seed $(arg seed) --z-sign $(arg z_sign) --engaged-topic mocomp/engaged_stamp_s --pump-topic mocomp/pump $(arg twin_args)">
      <remap from="oct_b_scan" to="oct/b_scan"/>
    </node>
    <node pkg="mocomp" type="mocomp_node" name="mocomp" output="screen"
          args="--config $(arg experiment) $(arg node_args)">
      <param name="controller" value="$(arg controller)"/>
      <param name="z_sign" value="$(arg z_sign)"/>
      <remap from="oct_b_scan" to="oct/b_scan"/>
    </node>
  </group>
</launch>
