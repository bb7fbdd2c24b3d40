"""The names fusion's functions accept, as plain data: registration presets, similarities, sizes.

Defined here, once, and imported by the modules that use them (which load
numpy, torch and SimpleITK), so that the ``usnav`` parsers can offer them as
``choices`` and defaults without importing the library. This module imports
nothing.
"""

__all__ = ["SLICE_PRESETS", "SIMILARITIES", "DEFAULT_MAX_MOTION", "FEMUR_SIZES", "FEMUR_STYLES",
           "PARTIAL_ENGINES"]

# fusion.cpd.partial.ENGINES: the EM engines of register_partial (auto: sparse on the CPU,
# dense on a GPU; sparse: fusion.cpd.sparse's truncated E-step; dense: the torch EM)
PARTIAL_ENGINES = ("auto", "sparse", "dense")

# fusion.mrf.PRESETS: the 2D US–3D US searches (see fusion.mrf), paper = seed 003's Algorithm 1
SLICE_PRESETS = ("paper", "fast")
# fusion.mrf: the similarity of a slice to the 2D image
SIMILARITIES = ("ssd", "ncc", "lncc")  # lncc: local 3×3-patch NCC (fusion.mrf.local_ncc)
# fusion.mrf prior (seed 003 §IV-C): labels stay within this of the start, per parameter.
# 20 mm covers the largest liver excursion of seed 003 eq. 7 (|a| = |(15, 7.5, 10)|
# = 19.5 mm); 0.6 rad is the largest rotation deviation of its §V-B protocol.
DEFAULT_MAX_MOTION = (0.6, 20.0)

# fusion.phantoms.femur.SIZES: slices, frame size (cols, rows), pixel spacing (mm); the same
# field of view at each size
FEMUR_SIZES = {
    "paper": {"n_slices": 297, "image_size": (720, 576), "pixel_mm": 0.07},
    "small": {"n_slices": 60, "image_size": (180, 144), "pixel_mm": 0.28},
    "tiny": {"n_slices": 24, "image_size": (120, 96), "pixel_mm": 0.42},
}
# fusion.phantoms.femur.STYLES: digital (seed 002's images) or fascia (like the real L14 recording)
FEMUR_STYLES = ("digital", "fascia")
