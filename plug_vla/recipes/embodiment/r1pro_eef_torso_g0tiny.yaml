# Galaxea R1 Pro eef_torso with G0Tiny's own data conventions (GalaxeaVLA 55d09c8 configs/data/r1pro/
# eef_torso.yaml + its processor): 6D as the first two ROWS of R, q01/q99 -> [-1, 1] as GalaxeaVLA's
# LinearNormalizer computes it (ranges < 1e-4: scale 1, offset -lo), stepwise action stats, global state
# stats, 0/100 for the action grippers only. What an imported G0Tiny checkpoint was trained with.
name: r1pro_eef_torso
convention: g0tiny
