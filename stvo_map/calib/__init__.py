"""Calibration stage: the camera of an uncalibrated input (``run --calib auto``).

KLT tracks and keyframes by parallax (:mod:`.klt_tracks`); COLMAP self-calibration on them with
checks and a confidence (:mod:`.self_calib`, mapping through :mod:`stvo_map.colmap.track_sfm`).
"""
