"""Cameras: devices and recordings turned into plain frames.

The vendor SDK (pyrealsense2) is imported only inside the modules that need it, so the rest of
the product imports without it.
"""
