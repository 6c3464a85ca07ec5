# @package _global_
# G0Tiny on a single-arm, two-camera robot (seeds/001's custom data-config sketch), arm joints + gripper
#
# Everything but the embodiment and the data is real/g0tiny_r1pro (seeds/001: "The cleaner option
# is to create a new data config ... and explicitly define your own shape_meta, camera keys, action
# keys"). The robot is declared in YAML: plug_vla/recipes/embodiment/single_arm.yaml (front_rgb + wrist_rgb,
# arm_joint 7 + gripper 1, action_size 32, obs_size 1).
defaults:
  - /real/g0tiny_r1pro
  - override /embodiment: single_arm
  - _self_

data:
  datasets:
    - repo_id: local/single_arm_my_task
      root: ${oc.env:PLUG_VLA_DATA,playground/Datasets}/single_arm/my_task
      fetch: >-
        record it on the robot: 50-100 successful episodes with observation.images.{front_rgb,wrist_rgb},
        observation.state.{arm_joint,gripper} and action.{arm_joint,gripper} (seeds/001's sketch),
        LeRobot v3.0, at {path}, or point data.datasets at yours
