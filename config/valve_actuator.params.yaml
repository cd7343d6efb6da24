# PLACEHOLDER: filled in by the plant/controller/tuner work.
# ROS 2 parameters file of the valve_actuator node (ros2 run ... --ros-args --params-file valve_actuator.params.yaml).
# Created empty so the workspace builds; setup.py fails the build if a listed config file is missing.
/**:
  ros__parameters: {}
