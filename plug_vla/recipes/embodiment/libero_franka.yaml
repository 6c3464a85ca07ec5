# LIBERO's Franka as the LeRobot LIBERO datasets record it: agentview + wrist 256 px, 8-D state, 7-D action
name: libero_franka
