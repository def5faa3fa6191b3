"""scflow: SCFlow 6D object pose refinement (Hai et al., CVPR 2023) as a pip-installable library.

Conventions, stated once for the whole package:
- lengths in millimetres; poses map model to camera, x_c = R x_m + t, as (B,4,4) float tensors;
- OpenCV camera (x right, y down, z forward); u = fx*x/z + cx; pixel (row v, col u) is the sample at the
  continuous image point (u, v), i.e. integer coordinates are pixel centres;
- BOP rotations are row-major 3x3, translations in mm.
"""

__version__ = "0.1.0"
