# DROID-SLAM evaluation_scripts/test_euroc.py.
filter_thresh: 2.4
warmup: 15
keyframe_thresh: 3.5
frontend_thresh: 17.5
frontend_window: 20
beta: 0.3
