<!--
  The compensation node next to a real OCT and robot:
    roslaunch mocomp mocomp.launch config:=paper-fig4a controller:=predictive
  `mocomp` must be on PATH (cargo install path/to/crates/mocomp-cli) or
  named by $MOCOMP_BIN. Private parameters (<param> below, or any hardware
  key: z_sign, pose_timeout_s, scan_period_s, ...) override the hardware
  file (hardware:=/path/to/hardware.toml); flags in node_args override both.
  `rosnode kill /<ns>/<name>` stops the robot (zero velocity) and ends it.
-->
<launch>
  <arg name="ns" default="/"/>
  <arg name="name" default="mocomp"/>
  <!-- The experiment whose task, controller, supervisor, segmenter and
       pipeline the node runs (a preset or a TOML file). -->
  <arg name="config" default="paper-fig4a"/>
  <!-- paper or predictive; empty: the experiment's own. -->
  <arg name="controller" default=""/>
  <!-- Robot z = z_sign x OCT depth: -1 when the robot's +Z points away
       from the eye. Check it on the robot before closing the loop. -->
  <arg name="z_sign" default="-1"/>
  <arg name="image_topic" default="/oct_b_scan"/>
  <arg name="pose_topic" default="/eye_robot/FrameEE"/>
  <arg name="velocity_topic" default="/eyerobot2/desiredTipVelocities"/>
  <!-- Any further flags of `mocomp node` (e.g. "hardware path/hw.toml",
       "record run.mcap", "segmenter unet"), each as -flag value. -->
  <arg name="node_args" default=""/>
  <group ns="$(arg ns)">
    <node pkg="mocomp" type="mocomp_node" name="$(arg name)" output="screen"
          args="--config $(arg config) $(arg node_args)">
      <param name="controller" value="$(arg controller)"/>
      <param name="z_sign" value="$(arg z_sign)"/>
      <remap from="oct_b_scan" to="$(arg image_topic)"/>
      <remap from="/eye_robot/FrameEE" to="$(arg pose_topic)"/>
      <remap from="/eyerobot2/desiredTipVelocities" to="$(arg velocity_topic)"/>
    </node>
  </group>
</launch>
