"""The bottom layer: types that flow, geometry, the camera model and the rig file."""
