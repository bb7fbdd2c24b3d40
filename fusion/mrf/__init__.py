"""2D US – 3D US registration by discrete MRF search (seed 003 §IV-C, Algorithm 1, eq. 5–6).

Lei et al. (seed 003) find the rigid ``us2d_from_us3d`` = ``para = (rx, ry,
rz, tx, ty, tz)`` that aligns the live 2D US image with a slice of the 3D US
volume, on a three-level pyramid (sampling rates 1/4, 1/2, 1). Each iteration
is a pairwise MRF with six nodes (one per parameter); node i has ``k`` labels
spread symmetrically over ``[−ρ_i, ρ_i]`` around its current value, and each
of the 15 edges (i, j) carries the table

    p(v_i, v_j) = SSD(I_2DUS, para_ij[I_3DUS])                       (eq. 5)

of the slice with only v_i and v_j changed. The labelling minimises the sum
over the edges (eq. 6); it is accepted if the true SSD at the new parameters
is lower; ``ρ_i ← ρ_i (1 − λ_i)``; a level stops after ``C`` iterations in a
row without improvement or ``N`` in total.

What differs from the paper, and why:

- **Exact minimisation.** The paper solves eq. 6 with Fast-PD (Komodakis et
  al., CVPR 2007), an approximate primal–dual solver. With six nodes the
  joint label space has only ``k⁶`` labellings (15,625 for k = 5), so
  :func:`minimise_pairwise` enumerates them all (vectorised, one 6-D sum of
  the 15 broadcast tables): it returns the global optimum of the MRF energy,
  not an approximation. Nothing needs hand-writing beyond that sum: no MRF
  library is required for six nodes.
- **Reused slices.** A table entry with a zero label (k odd) is a slice with
  one or no parameter changed, shared by several tables; for k = 5 an
  iteration has 1 + 6·4 + 15·4² = 265 distinct slices, not 15·25 = 375
  (:func:`distinct_slices`). The all-zero slice is the current parameters,
  whose SSD is already known, and the accepted labelling's SSD is looked up
  when it changes at most two parameters.
- **SSD as a mean.** Pixels that fall outside the volume or outside the fan
  are masked (:mod:`fusion.slicing`), so the SSD is divided by the number of
  pixels inside; otherwise a pose that leaves the volume would look better.
- **Prior.** The start is the transform at the reference breath-hold, and
  every parameter is kept within ``max_motion`` of it (seed 003: "the
  maximum amplitude of liver motion ... limit[s] the range of the discrete
  label space"); slices outside get an infinite cost and are not sampled.
- **Rotation centre.** The paper does not say about which point its Euler
  angles turn. Turning them about the us3d origin (the probe face, here)
  couples every rotation with a large translation of the deeper pixels, so
  the search runs in centred variables (ITK's centred transforms): the
  angles are the parameters' own, and the translation labels move the
  tissue point under the fan's centroid (:func:`params_from_search`).
  Results, starts and the prior are in the parameters themselves.

Presets (:data:`PRESETS`): ``paper`` is the paper's search exactly (k = 5;
radii 5/3/1 mm and 0.2/0.15/0.1 rad over the three levels; λ = 0.1; C = 30;
N = 200; SSD on every fan pixel). ``fast`` is built to be quick on a CPU
and to keep working from the far starts of seed 003 §V-B (up to 0.6 rad and
15 mm per parameter). From there, with speckle independent between the two
images, a single search path — the paper's MRF, or the screen's best pose
refined — often ends in a false minimum: the coarse levels' similarity has
minima as low as the truth's, while at full resolution the truth ranks
first. So the fast preset keeps several hypotheses through the pyramid and
lets the finest level choose:

1. a 1/8 level screens 4,096 Sobol points of the prior box by NCC, first on
   200 of its 800 fan pixels and then its best 512 on all 800 (the same end
   poses as scoring all 4,096 on 800 in every registration measured, 0.1 s
   sooner), and polishes the 32 best (and the start) with ten
   Levenberg–Marquardt steps each (:func:`global_level`); NCC rather than a
   mean SSD because it does not reward poses whose overlap with the volume
   keeps only the darker part of the image; the 8 best go on;
2. at 1/4 and 1/2, each hypothesis gets ten Levenberg–Marquardt steps of the
   chosen similarity on 2,000 fan pixels (:func:`refine_level`); 3, then 2,
   go on;
3. at full resolution the 2 get ten steps on 8,000 fan pixels, and the one
   with the better similarity on every fan pixel is the result.

The Levenberg–Marquardt steps take the Jacobian from the volume's gradient
at 1/8, 1/4 and 1/2 (:mod:`.jacobian`: one 4-channel sample a pixel) and
central differences at full resolution (12 probe slices a step; forward
differences, 6, lost half the successes on the §V-B registrations), and stop
a hypothesis once its step is under a twentieth of the difference step
(``LevelSettings.step_tolerance``). A pose's normal equations are sampled
once: after a rejected step the hypothesis steps again, more damped, from
the system it has (:mod:`.lm_steps`). All hypotheses' probes are sampled in
one batch and their steps solved in one batch of array operations
(:func:`refine_many`); the similarities are one-pass sums (matrix products
with the image's 1, t, t²) over trilinear samples that read 0 outside the
volume, where they are masked anyway. ``SearchSettings.carry_start`` (off in
the presets) also carries the start's own descendant to the next level
where the level's best outrank it.

The fast preset's cost is bounded by design, not by the image's size (issue
21): an image of more than 80,000 pixels is first reduced by the smallest
integer factor that brings it under (an 820 × 616 frame at 0.085 mm against
0.5 mm voxels is searched as 273 × 205 pixels), never to pixels coarser than
the volume's finest voxel (:func:`image_reduction`); every level samples a
fixed number of pixels; the last two hypotheses are judged on every fan
pixel (a 40,000-pixel subset lost successes and saved no time). The
``paper`` preset sets no bound: Algorithm 1 on every pixel.

Similarities: ``ssd`` (eq. 5, the mean over the pixels inside), ``ncc``
(global, for images whose gain differs) and ``lncc``, local NCC over 3 × 3
patches (:mod:`.local_ncc`), a structure-based similarity measured against
both on the suite (``usnav bench slice-registration --suite``).

The MRF iterations of Algorithm 1 are left out of ``fast``: an MRF iteration
samples 265 slices where a Levenberg–Marquardt step samples 17, and running
them on each hypothesis instead was slower and succeeded less often (the
measurements: README, ``usnav bench slice-registration``). Any level can
still run them (``max_iterations`` > 0), with one hypothesis or several.

Modules: :mod:`.settings` (levels, searches, presets), :mod:`.levels` (one
level's MRF search, screen and Levenberg–Marquardt steps), :mod:`.lm_steps`
(the steps' normal equations and damping), :mod:`.jacobian` (the gradient
Jacobian), :mod:`.sobol` (the screen's points), :mod:`.local_ncc`
(the patch similarity), :mod:`.registration`
(:func:`prepare_volume`, :func:`register_slice`).
"""

from fusion.mrf.levels import (
    EDGES,
    brute_force_pairwise,
    distinct_slices,
    global_level,
    label_offsets,
    minimise_pairwise,
    mrf_level,
    params_from_search,
    refine_level,
    refine_many,
    search_frame,
    search_from_params,
    slice_plan,
)
from fusion.mrf.registration import (
    SliceRegistrationResult,
    image_reduction,
    prepare_volume,
    pyramid_factors,
    register_slice,
)
from fusion.mrf.settings import (
    DEFAULT_MAX_MOTION,
    PRESETS,
    SIMILARITIES,
    LevelSettings,
    SearchSettings,
    with_levels,
)

__all__ = [
    "EDGES",
    "LevelSettings",
    "SearchSettings",
    "PRESETS",
    "SIMILARITIES",
    "DEFAULT_MAX_MOTION",
    "SliceRegistrationResult",
    "label_offsets",
    "search_from_params",
    "params_from_search",
    "search_frame",
    "global_level",
    "distinct_slices",
    "slice_plan",
    "minimise_pairwise",
    "brute_force_pairwise",
    "mrf_level",
    "refine_level",
    "refine_many",
    "prepare_volume",
    "image_reduction",
    "pyramid_factors",
    "register_slice",
    "with_levels",
]
