"""The shape transforms of test-time augmentation (no imports at load: the CLI reads its default at start-up).

A pass embeds the shape's views under one transform, ``(azimuth shift of the shape, deg; mirror)``
(:func:`pfs_cli.views.select_views`); predict undoes each pass's transform on its outputs
(:func:`pfs_cli.model.decode.untransform_outputs`) and averages them.
"""

# The shape transforms of test-time augmentation: (azimuth shift of the shape, deg; mirror).
# Training draws shifts in +-45 deg (AugmentConfig.azimuth_shift_deg) and mirrors half the samples.
TTA_TRANSFORMS = tuple((float(s), f) for f in (False, True) for s in (0, 15, 30, 45))

# Cheaper subsets, by number of passes (benchmarks/trials.md, session 4: on the validation set 2 passes
# come within 2 points of 8 at a quarter of the shape-side cost). Row 0 is always the plain shape.
TTA_PASS_COUNTS = (1, 2, 4, 8)

# The default count (``--tta`` without ``--tta-passes``) follows the refinement (benchmarks/trials.md, sessions
# 21-22, the validation sets): with it, 4 passes matched 8 (359 hits of 426 either way) at half the shape-side
# work of a cold predict; the network alone loses with 4 (319 hits against 330), so without it 8. ``pfs
# embed-shape`` stores 8 (an embedding serves any fewer: predict takes the rows of its own passes).
REFINED_TTA_PASSES = 4
NETWORK_TTA_PASSES = 8


def default_tta_passes(refine: bool) -> int:
    """The test-time passes of ``--tta`` when ``--tta-passes`` is not given: 4 when the refinement runs, else 8."""
    return REFINED_TTA_PASSES if refine else NETWORK_TTA_PASSES


def tta_transforms(passes: int) -> tuple:
    """The (shift_deg, flip) transforms of ``passes`` test-time passes: 1 = none, 2 = shifts 0/30,
    4 = shifts 0/30 with and without the mirror, 8 = :data:`TTA_TRANSFORMS`."""
    if passes not in TTA_PASS_COUNTS:
        raise ValueError(f"test-time passes must be one of {', '.join(map(str, TTA_PASS_COUNTS))}, got {passes}")
    if passes == 8:
        return TTA_TRANSFORMS
    shifts = (0.0,) if passes == 1 else (0.0, 30.0)
    mirrors = (False, True) if passes == 4 else (False,)
    return tuple((sh, f) for f in mirrors for sh in shifts)


def predictor_tta(tta: bool, passes: int | None):
    """The :class:`pfs_cli.predict.Predictor` ``tta`` argument of the options ``--tta/--no-tta`` and ``--tta-passes``
    (None: :func:`default_tta_passes`); a count that is not offered is one :class:`pfs_cli.errors.PfsError` line."""
    if passes is not None and passes not in TTA_PASS_COUNTS:
        from .errors import PfsError

        raise PfsError(f"--tta-passes {passes}: must be one of {', '.join(map(str, TTA_PASS_COUNTS))}")
    return (passes or True) if tta else False
