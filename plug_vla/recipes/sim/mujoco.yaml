# our MuJoCo pick task (two cubes, two instructions)
name: mujoco
