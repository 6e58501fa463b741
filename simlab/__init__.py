"""simlab: a Mitsuba 3 simulator of colonoscopy sequences with exact ground truth.

Units are millimetres and radians; camera frames follow OpenCV (+x right, +y down, +z forward).
simlab never imports torch; it meets colonorm only through the on-disk C3VD-layout dataset.
"""

__version__ = "0.1.0"

from simlab.backend import BackendError, select_libllvm

try:  # drjit reads DRJIT_LIBLLVM_PATH once, when it is first imported: choose it before anyone can.
    select_libllvm()
except BackendError:
    pass  # simlab.backend.mitsuba() raises it again, with the install hint, when rendering starts
