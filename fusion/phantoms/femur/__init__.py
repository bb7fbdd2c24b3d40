"""Digital femur phantom: a robot sweeps a linear probe along a thigh, 2D B-mode slices and truth.

Seed 002 (3D femur reconstruction using a robotized ultrasound probe, §II
and §IV) sweeps a probe held by a 5-DOF robot along a leg: 297 parallel,
evenly spaced transverse slices 0.6061 mm apart (18 cm), 720 × 576 pixels,
and rebuilds the femur's upper surface. No public recording comes with the
true bone surface, so this package makes one from a seed:

- **Anatomy** in the leg frame (LPS, mm; the leg lies supine along z, the
  probe on the anterior thigh looks posterior, +y): a femoral shaft whose
  cross-section at height z is an ellipse with centre ``c(z)`` and semi-axes
  ``a(z), b(z)``. The centre line is inclined (femoral shaft obliquity), bowed
  anteriorly (radius of curvature about 1.1 m) and the radius narrows
  towards mid-shaft and widens towards the condyles; a cortical shell of 4–6
  mm around the medullary canal. Above it: skin, subcutaneous fat with septa,
  the fascia lata and muscle with intermuscular septa and a smooth random
  fibre texture (a 3D field, so neighbouring slices agree).
- **Robot poses** (seed 002 eq. 1–2): the probe pose is the chain
  ``world_from_probe = T0 · T1 · T2 · T3`` (world ← robot base ← end
  effector ← probe support ← probe) and the pixel map ``P`` scales (u, v) by
  the pixel spacing. The robot moves the probe in equal steps along the leg,
  following the skin; the sequence records ``T1`` per frame
  (``EndEffectorToRobotBaseTransform``), the composed chain
  (``ProbeToTrackerTransform``, "Tracker" being the world frame) and ``P``
  (``ImageToProbeTransform``).
- **What the poses do not know**: the probe sits on the skin with small
  placement errors (in-plane translation σ ≈ 0.15 mm, rotations σ ≈ 0.2°,
  drawn per slice) and the leg moves a little during the sweep (a smooth,
  zero-mean sway of about 0.5 mm RMS). The true in-plane displacement of the
  image content of every slice is written to the truth file.
- **B-mode**: circular complex Gaussian scatterers scaled by tissue
  echogenicity and convolved with an anisotropic Gaussian PSF, so the
  envelope of homogeneous tissue is Rayleigh distributed (J. W. Goodman,
  *Speckle Phenomena in Optics*, 2007) — the model seed 002's MAP denoiser
  assumes; a specular bone echo centred on the interface whose amplitude
  falls with the angle between beam and surface normal (cos³), an acoustic
  shadow below the bone surface along each beam, a net depth attenuation
  after time-gain compensation, electronic noise, and an 8-bit display that
  saturates on the bone echo. Displayed grey levels are linear in the
  envelope (no log compression), as the Rayleigh model of the denoiser needs.
  The noise-free image (the Rayleigh mean at every pixel) is kept for
  denoising scores.
- **Styles**: ``style="digital"`` (the above) or ``style="fascia"``, made to
  look like the real L14 bone recording: intermuscular fascia lines as bright
  as the bone echo, a grey rather than black shadow, and black columns beside
  the imaging field (57 % of the frame's width); same leg, poses and truth.
- **Truth**: the outer (periosteal) bone surface as a triangle mesh in the
  world frame at the leg's rest pose (LPS), the canal surface, the visible
  part of the surface (normals within 60° of the beam, inside the swept
  field of view), and every transform.

Written with numpy/OpenCV because no library simulates robot-swept bone
ultrasound with its true surface; every slice is an affine map of its pixel
grid into the leg, so anatomy is evaluated analytically per pixel and the
PSF is two separable Gaussian blurs.

The package is split by responsibility:

- :mod:`~fusion.phantoms.femur.anatomy`: the analytic leg and femur
  (:class:`FemurAnatomy`) and its surface mesh;
- :mod:`~fusion.phantoms.femur.robot`: the robot chain (seed 002 eq. 2), the
  pixel map and the sway of the leg;
- :mod:`~fusion.phantoms.femur.render`: B-mode rendering of one slice;
- :mod:`~fusion.phantoms.femur.case`: :class:`FemurCase`, its truth,
  :func:`make_femur_case` and :func:`write_femur_case`.
"""

from fusion.phantoms.femur.anatomy import FemurAnatomy, femur_surface_mesh
from fusion.phantoms.femur.case import (
    SIZES,
    SLICE_SPACING_MM,
    FemurCase,
    make_femur_case,
    write_femur_case,
)
from fusion.phantoms.femur.robot import calibration_chain

__all__ = [
    "SLICE_SPACING_MM",
    "SIZES",
    "FemurCase",
    "FemurAnatomy",
    "make_femur_case",
    "write_femur_case",
    "calibration_chain",
    "femur_surface_mesh",
]
