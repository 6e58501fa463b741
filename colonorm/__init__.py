"""colonorm: surface-normal based colonoscopy reconstruction (NormDepth + normal-depth refinement)."""

__version__ = "0.1.0"
