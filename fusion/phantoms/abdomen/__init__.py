"""Digital abdomen phantom: a CT and a 3D ultrasound of one liver, with ``us3d_from_ct`` known.

Seed 003 (Lei et al., "Robotic needle insertion with 2D ultrasound – 3D CT
fusion guidance", §IV-B and §V) registers a 3D US volume of the liver to the
preoperative CT through the intrahepatic vessels and scores it by the
distance between tumour centroids (1.32 mm). No public data set has such a
pair with its true transform, so this package makes one from a seed:

- **Anatomy** as analytic shapes in the patient frame (LPS, mm): an elliptic
  body with skin/fat and muscle layers, a spine, optional ribs, a smooth liver
  (an ellipsoid tapered towards the left lobe with low-frequency bumps),
  portal and hepatic vessel trees grown inside it (tapered segments, radii
  1–8 mm, children by Murray's law ``r³ = r₁³ + r₂³``, C. D. Murray, PNAS 12,
  1926), and tumours (ellipsoids of 5–20 mm).
- **CT** at a clinical voxel size in Hounsfield units (portal venous phase:
  contrast-enhanced vessels, hypodense tumours), blurred by a small PSF and
  with Gaussian noise.
- **3D US** of a region of the liver as a volume probe on the right anterior
  wall sees it (seed 003 §V-B: 460 × 375 × 128 voxels of 0.34 × 0.34 × 0.66
  mm): circular complex Gaussian scatterers scaled by tissue echogenicity and
  convolved with an anisotropic Gaussian PSF, so the envelope is Rayleigh
  distributed (J. W. Goodman, *Speckle Phenomena in Optics*, 2007; R. F.
  Wagner et al., IEEE Trans. Sonics Ultrason. 30(3), 1983); specular echoes
  from the axial impedance gradient (bright boundaries); anechoic vessel
  lumens; a smooth echogenicity texture (a few %) fixed to the tissue (shared
  by every acquisition of the anatomy, while the speckle is drawn anew);
  frequency-dependent attenuation accumulated along each beam with a
  time-gain compensation that under-compensates (depth fall-off) and makes
  bone cast an acoustic shadow; log compression to 8 bits.
- **Breathing**: the liver and everything in it translates by seed 003 eq. 7,
  ``P(t) = a cos²(π t / T − π/2)`` with ``a = [15, 7.5, 10]`` mm and ``T = 4``
  s; the body wall, ribs and probe stay put. The CT is the reference breath
  hold ``t = 0``; the US is taken at ``breath_hold_s``, so ``us3d_from_ct =
  us3d_from_patient · Translation(P(t))``. The paper gives the amplitudes on
  its motion platform's axes; here the 15 mm is craniocaudal (inferior), the
  7.5 mm anteroposterior (anterior) and the 10 mm left–right (medial).

Everything is hand-written with numpy/scipy because no library simulates a
paired CT/US of the same anatomy with a known transform; the geometry is
rasterised per primitive inside its bounding box (tapered segments by
point-to-segment distance), so a paper-size case takes seconds.

The package is split by responsibility:

- :mod:`~fusion.phantoms.abdomen.anatomy`: tissue labels, the body, liver,
  vessel trees, ribs, tumours and the probe pose;
- :mod:`~fusion.phantoms.abdomen.grids`: the CT and US voxel grids and the
  anatomy rasterised on them as label maps;
- :mod:`~fusion.phantoms.abdomen.ct`: CT intensities (HU);
- :mod:`~fusion.phantoms.abdomen.us`: the 3D US B-mode simulation (texture,
  speckle, specular echoes, attenuation);
- :mod:`~fusion.phantoms.abdomen.case`: :class:`AbdomenCase`, its truth,
  :func:`make_abdomen_case` and :func:`write_abdomen_case`.
"""

from fusion.breathing import (
    BREATHING_AMPLITUDE_MM,
    BREATHING_AXES_LPS,
    BREATHING_PERIOD_S,
    breathing_displacement,
)
from fusion.phantoms.abdomen.anatomy import LABELS, VESSEL_LABELS
from fusion.phantoms.abdomen.case import AbdomenCase, make_abdomen_case, write_abdomen_case
from fusion.phantoms.abdomen.ct import CT_HU, CT_NOISE_HU
from fusion.phantoms.abdomen.grids import SIZES
from fusion.phantoms.abdomen.us import TEXTURE_STD

__all__ = [
    "LABELS",
    "VESSEL_LABELS",
    "CT_HU",
    "CT_NOISE_HU",
    "BREATHING_AMPLITUDE_MM",
    "BREATHING_AXES_LPS",
    "BREATHING_PERIOD_S",
    "SIZES",
    "TEXTURE_STD",
    "AbdomenCase",
    "breathing_displacement",
    "make_abdomen_case",
    "write_abdomen_case",
]
