# LIBERO (robosuite) behind the SimEvalCallback / plug-vla eval: one suite, the anchors' protocol
name: libero
suite: libero_goal  # seeds/000: "evaluate only one suite, such as libero_goal, to confirm the full pipeline"
