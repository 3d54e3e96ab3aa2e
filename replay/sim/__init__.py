"""The embedded MuJoCo tabletop simulation: a LIBERO stand-in with a gantry gripper, four suites and seven axes."""
