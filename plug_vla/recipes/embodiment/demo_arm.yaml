# the MuJoCo demo arm: front + wrist cameras, 10-D state, EEF target + gripper action
name: demo_arm
