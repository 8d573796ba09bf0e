# DROID-SLAM demo.py as run by its README demo command (the same values as its defaults).
{}
