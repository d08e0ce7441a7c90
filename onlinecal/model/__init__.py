"""The constant description of the world: the arm (kinematics, robots,
parameters), the cameras and the object, the motion model, the setup and
config, the image measurement."""
