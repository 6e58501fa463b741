"""simlab: a Mitsuba 3 simulator of colonoscopy sequences with exact ground truth.

Units are millimetres and radians; camera frames follow OpenCV (+x right, +y down, +z forward).
simlab never imports torch; it meets colonorm only through the on-disk C3VD-layout dataset.
"""

__version__ = "0.1.0"
