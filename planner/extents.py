"""The sizes a cell and its robot description are held to, in metres: a number past them is
a unit mistake (millimetres read as metres) or hostile, and the collision model, the
motion bounds of DCC and the certificates all assume finite, physical geometry."""

MAX_REACH_M = 20.0  # every position lies within this distance of its frame's origin
MIN_SIZE_M = 1e-3  # smallest obstacle side, radius or length
MAX_SIZE_M = 10.0  # largest side, radius or length of an obstacle or of a robot's collision primitive
MAX_MESH_SCALE = 1e3  # largest factor a mesh's vertices are scaled by (its extent is bounded by MAX_REACH_M)
