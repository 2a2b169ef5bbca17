"""Perception: camera rendering, OpenCV pipeline detection, filterpy state estimation.

Empty in this release: the perception issue builds it.
"""
