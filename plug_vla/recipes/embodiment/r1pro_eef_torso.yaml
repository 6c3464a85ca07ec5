# Galaxea R1 Pro eef_torso (GalaxeaVLA configs/data/r1pro/eef_torso.yaml): 3 cameras, 24-D state and action
name: r1pro_eef_torso
