"""What is plugged in: webcams (V4L2 and udev), OAKs (depthai) and serial ports (pyserial).

The listing reads the system tools' own output (``udevadm info``, ``v4l2-ctl``) and the vendor
APIs, so its parsers are tested on outputs recorded as the tools print them.
"""
