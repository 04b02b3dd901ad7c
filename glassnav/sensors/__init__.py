"""Live sensors and their own recording formats: the XM125 radar (acconeer-exptool), Acconeer .h5
recordings, the RealSense camera (pyrealsense2). Optional dependencies are imported only when used."""
