"""colonorm's camera models: pinhole and the omnidirectional (Scaramuzza) model of C3VD.

They are the format layer's (:mod:`colonorm.layout.cameras`, where the formulas, conventions and
both readings of C3VD's affine are documented): simlab renders with the very same classes, and
colonorm reads them back from ``meta.json`` with :func:`camera_from_meta`. This module re-exports
them under the names colonorm has always used; colonorm never imports simlab.
"""

from __future__ import annotations

from colonorm.layout.cameras import *  # noqa: F401,F403  (re-exported: its __all__)
from colonorm.layout.cameras import __all__  # noqa: F401
