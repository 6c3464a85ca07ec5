# A single-arm robot with one gripper and two cameras, declared in YAML (seeds/001's data-config sketch)
name: custom
# seeds/001 "A single-arm robot with one gripper and two cameras might start with a skeleton like
# this": shape_meta action/state = arm_joint 7 + gripper 1, images front_rgb / wrist_rgb raw
# [3, 480, 640], action_size 32, obs_size 1. Keys follow the Galaxea LeRobot layout
# (observation.images.<name>, observation.state.<part>, action.<part>). Normalization: min/max from
# dataset stats as the R1 Pro config does ("action and state are normalized from dataset
# statistics"); the sketch gives no gripper range, so the gripper is min/max too, and actions stay
# absolute joint targets (the sketch has no relative transform).
horizon: 32
spec:
  name: single_arm
  cameras:
    - {name: front_rgb, key: observation.images.front_rgb, shape: [3, 480, 640]}
    - {name: wrist_rgb, key: observation.images.wrist_rgb, shape: [3, 480, 640]}
  state:
    - {key: observation.state.arm_joint, dim: 7, norm: min_max}
    - {key: observation.state.gripper, dim: 1, norm: min_max}
  action:
    - {key: action.arm_joint, dim: 7, norm: min_max}
    - {key: action.gripper, dim: 1, norm: min_max}
