"""A small, physically faithful synthetic event world.

scene (textured room + boxes) -> camera trajectory -> renderer (irradiance, depth, points,
flow) -> ESIM-style event simulator, DAVIS-like frame camera, VLP-16-like LiDAR and a dense
map -> writers in the real dataset layouts (MVSEC, ECD, VECtor, N-Caltech101, N-Cars).
"""
