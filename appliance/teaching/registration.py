# Substrate segmentation and rigid registration of two scans of one substrate put back on the belt by hand.
"""Segmentation and rigid registration in the system frame.

The operator lifts the substrate off the belt to add a component and puts it back by hand, so two scans differ
by a translation and a rotation of any angle (even near 180 degrees for a near-square slice of bread), and the
later one has an extra component on top. Registration therefore works in three steps:

1. coarse: centroids of the footprints and a full circle of candidate rotations (the principal axis of a
   near-square slice is meaningless), scored by footprint xor on a coarse grid; the turn nearest the prior
   (no turn, or the caller's initial estimate) is always a candidate;
2. the candidates are refined by ECC (Euclidean motion) on the heights, with missing data masked, and each
   is scored by its mean height mismatch (outline and relief: dome, crust, texture, earlier components);
3. the region that changed (the new component, and whatever moved) is found from the residual and excluded,
   and the registration is repeated, so the new component does not pull the substrate's alignment.

Orientation ambiguity: a round, square or rectangular outline fits equally at several turns, and nothing
but the relief may tell them apart. Every score carries the sensor's noise (about 0.8 sigma of the height
difference even at the right turn), so candidates are compared by their excess over that floor: those
within TIE_FRACTION of the best excess (or TIE_MM) are equally good, and the one nearest the prior wins (an
operator puts the substrate back roughly as it lay). The Registration says how many equally good turns there
were and which others they were.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from appliance.errors import ImagingError
from appliance.teaching.geometry import (
    Affine2D,
    bbox_slices,
    disc_kernel,
    downsample,
    downsample_shift,
    fill_holes,
    largest_blobs,
    mask_moments_mm,
    warp_heights,
    warp_mask,
    wrap_deg,
)

SUBSTRATE_THRESHOLD_MM = 2.0     # heights above this (over the belt) belong to an item
MIN_SUBSTRATE_AREA_MM2 = 400.0   # smaller blobs are crumbs or noise, not a substrate
CLOSE_RADIUS_MM = 2.0            # bridges missing pixels at the outline and a container's floor gap
COARSE_PITCH_MM = 2.0            # grid of the coarse rotation search
COARSE_STEP_DEG = 5.0
N_REFINED_CANDIDATES = 4
CROP_MARGIN_MM = 12.0
ECC_MAX_ITER = 80
ECC_EPS = 1e-6
ECC_GAUSS_PX = 5
CHANGE_MIN_MM = 1.0              # residuals above this (or NOISE_K sigma) count as a change, not noise
NOISE_K = 4.0
CHANGE_DILATE_MM = 3.0           # exclusion margin around a change: its outline blurs the heights nearby
N_EXCLUSION_ROUNDS = 2
TIE_FRACTION = 0.25              # candidate fits whose excess over the noise floor is this close to the
TIE_MM = 0.01                    # best one's (relative, or absolute in mm) are equally good
SAME_TURN_DEG = 3.0              # refined candidates closer than this are one solution
NOISE_FLOOR_PER_SIGMA = math.sqrt(2.0 / math.pi)  # mean |d| of pure Gaussian noise of sigma 1
OUTLINE_MARGIN_MM = 3.0          # changes are looked for this far inside the outline only
PROBE_TURN_DEG = 6.0             # a pixel whose height changes when its scan turns this far shows the turn
PROBE_CHANGE_MM = 1.0            # ... by more than this, plus its slope times
PROBE_EDGE_MM = 0.7              # ... how far sampling moves an edge (half the camera's 1.4 mm cross pitch)
PROBE_DILATE_MM = 2.0            # ... and so do the pixels this close to it (both sides of an edge)
OUTLINE_PROBE_RATIO = 3.0        # the outline is turned by PROBE_TURN_DEG and by this much less: where its
OUTLINE_GROWTH = 2.0             # mismatch grows this many times from one to the other, it fixes the turn
UNSEEN_REACH_MM = 2.0            # ... and none this close to a pixel the camera did not see (_near_unseen)
MIN_TURN_EVIDENCE_MM2 = 40.0     # less such area than this, and the scans do not fix the turn
TURN_SEARCH_DEG = 6.0            # the turn is searched this far either side of the ECC's on the evidence
TURN_SEARCH_STEPS_DEG = (0.5, 0.1, 0.02)
TURN_SEARCH_MARGIN_MM = 6.0


@dataclass(frozen=True)
class Registration:
    """``moving_to_fixed`` maps mm in the moving scan's frame to mm in the fixed scan's frame."""

    moving_to_fixed: Affine2D
    ecc: float                 # correlation of heights over the compared pixels (1 = identical)
    residual_mm: float         # robust sigma of the height difference outside the changes
    changed_fixed: np.ndarray  # bool, fixed frame: where the scans differ (excluded from the final fit)
    orientations: int = 1      # equally good distinct turns found (1: the scans fix the rotation)
    alternatives_deg: tuple[float, ...] = ()  # the rotations of the other equally good turns
    prior_deg: float = 0.0     # the turn ties were resolved towards

    @property
    def theta_deg(self) -> float:
        return self.moving_to_fixed.rotation_deg


def substrate_footprint(height_mm: np.ndarray, pitch_mm: float, *,
                        threshold_mm: float = SUBSTRATE_THRESHOLD_MM,
                        min_area_mm2: float = MIN_SUBSTRATE_AREA_MM2, what: str = "scan",
                        noun: str = "substrate") -> np.ndarray:
    """The largest connected blob above ``threshold_mm``, interior gaps filled (boolean, same shape)."""
    known = np.isfinite(height_mm)
    above = known & (height_mm > threshold_mm)
    above |= occluded_between(above, known)
    r = max(1, round(CLOSE_RADIUS_MM / pitch_mm))
    above = cv2.morphologyEx(above.astype(np.uint8), cv2.MORPH_CLOSE, disc_kernel(r)).astype(bool)
    # Fill before choosing the blob: a container's wall ring and the bed inside it are one substrate even
    # where a strip of bare floor (below the threshold) separates them.
    labels, areas = largest_blobs(fill_holes(above))
    if len(areas) <= 1:
        raise ImagingError(f"{what}: no {noun} found (nothing higher than {threshold_mm} mm above the belt)")
    k = int(np.argmax(areas))
    area_mm2 = areas[k] * pitch_mm**2
    if area_mm2 < min_area_mm2:
        raise ImagingError(f"{what}: no {noun} found (largest item is {area_mm2:.0f} mm^2, less than "
                           f"{min_area_mm2:.0f} mm^2)")
    return labels == k


def occluded_between(above: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Missing pixels with the item on both sides along x (rows): what a tall edge hides from the oblique
    camera, which looks back along the belt. A wall hides the floor behind it; the floor and the wall's top
    are one item, however little of the side walls that would close the ring was seen. A shadow cast onto
    the belt has belt, not item, beyond it, and stays outside."""
    out = np.zeros(above.shape, bool)
    if not above.any():
        return out
    # Only between the first and last item row of a column, so only within the items' bounding box.
    rs, cs = bbox_slices(above, 0)
    above, known = above[rs, cs], known[rs, cs]
    height = above.shape[0]
    rows = np.arange(height, dtype=np.int32)[:, None]
    last = np.maximum.accumulate(np.where(known, rows, np.int32(-1)), axis=0)
    nxt = np.minimum.accumulate(np.where(known, rows, np.int32(height))[::-1], axis=0)[::-1]
    cols = np.arange(above.shape[1], dtype=np.int32)[None, :]
    padded = np.vstack([above, np.zeros((1, above.shape[1]), bool)])  # row -1 and row height: not item
    before = padded[last, cols]
    after = padded[np.minimum(nxt, height), cols]
    out[rs, cs] = ~known & before & after
    return out


def filled_heights(height_mm: np.ndarray, footprint: np.ndarray, pitch_mm: float) -> np.ndarray:
    """Heights with missing pixels replaced: belt level (0) outside the footprint, local mean inside."""
    valid = np.isfinite(height_mm)
    values = np.where(valid, height_mm, 0.0).astype(np.float32)
    sigma_px = max(1.0, 2.0 / pitch_mm)
    num = cv2.GaussianBlur(values * valid, (0, 0), sigma_px)
    den = cv2.GaussianBlur(valid.astype(np.float32), (0, 0), sigma_px)
    local = np.where(den > 1e-3, num / np.maximum(den, 1e-3), 0.0)
    out = np.where(valid, values, np.where(footprint, local, 0.0))
    return out.astype(np.float32)


@dataclass
class _Prepared:
    heights: np.ndarray    # filled, cropped
    valid: np.ndarray      # cropped validity (measured pixels, or belt outside the footprint)
    footprint: np.ndarray  # cropped
    offset_mm: np.ndarray  # mm of crop pixel (0, 0) in the full frame
    full_shape: tuple[int, int]


def _prepare(height_mm: np.ndarray, footprint: np.ndarray, pitch_mm: float) -> _Prepared:
    rows, cols = bbox_slices(footprint, round(CROP_MARGIN_MM / pitch_mm))
    h = height_mm[rows, cols]
    fp = footprint[rows, cols]
    # Missing pixels on the belt are belt (shadows behind the substrate); inside they are unknown.
    valid = np.isfinite(h) | ~cv2.dilate(fp.astype(np.uint8), disc_kernel(2)).astype(bool)
    return _Prepared(filled_heights(h, fp, pitch_mm), valid, fp,
                     np.array([rows.start * pitch_mm, cols.start * pitch_mm]), height_mm.shape)


def _coarse_candidates(fixed: _Prepared, moving: _Prepared, pitch_mm: float, n_best: int) -> list[Affine2D]:
    """Centroid-aligned rotations over the full circle, best footprint xor first (crop frames)."""
    c_f, _ = mask_moments_mm(fixed.footprint, pitch_mm)
    c_m, _ = mask_moments_mm(moving.footprint, pitch_mm)
    scale = max(1, round(COARSE_PITCH_MM / pitch_mm))
    coarse_pitch = pitch_mm * scale
    f_small = downsample(fixed.footprint, scale) >= 0.5
    m_small = downsample(moving.footprint, scale) >= 0.5
    # Downsampling moves pixel centres by (scale - 1) / 2 fine pixels: keep the mm frame exact.
    shift = downsample_shift(pitch_mm, scale)
    scored = []
    for theta in np.arange(0.0, 360.0, COARSE_STEP_DEG):
        t = Affine2D.rigid(float(theta), c_m, c_f)
        t_small = shift.inverse().compose(t).compose(shift)
        warped = warp_mask(m_small, t_small, f_small.shape, coarse_pitch)
        scored.append((int(np.count_nonzero(warped ^ f_small)), float(theta), t))
    scored.sort(key=lambda s: s[0])
    picked: list[tuple[int, float, Affine2D]] = []
    for s in scored:
        # Distinct local minima only: neighbours of a picked angle are the same basin.
        if all(abs(wrap_deg(s[1] - p[1])) > 2.5 * COARSE_STEP_DEG for p in picked):
            picked.append(s)
        if len(picked) == n_best:
            break
    return [p[2] for p in picked]


def _ecc_refine(fixed: _Prepared, moving: _Prepared, init: Affine2D, pitch_mm: float,
                fixed_mask: np.ndarray, moving_mask: np.ndarray,
                motion: int = cv2.MOTION_EUCLIDEAN) -> tuple[Affine2D, float]:
    """ECC refinement (Euclidean, or ``motion``) of a crop-frame moving->fixed transform; returns (transform,
    ecc).

    OpenCV's Euclidean ECC recovers the angle from its sine, so it cannot hold a rotation beyond 90 degrees:
    the moving image is first warped by ``init`` and ECC only finds the small remaining correction.
    """
    shape = fixed.heights.shape
    pre = warp_heights(moving.heights, init, shape, pitch_mm)
    pre_mask = warp_mask(moving_mask, init, shape, pitch_mm) & np.isfinite(pre)
    pre = np.where(np.isfinite(pre), pre, 0.0).astype(np.float32)
    warp = np.eye(2, 3, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, ECC_MAX_ITER, ECC_EPS)
    try:
        ecc, warp = cv2.findTransformECCWithMask(
            fixed.heights, pre, fixed_mask.astype(np.uint8), pre_mask.astype(np.uint8),
            warp, motion, criteria, ECC_GAUSS_PX)
    except cv2.error:
        return init, -1.0  # did not converge: keep the coarse estimate and let the score decide
    # ECC's warp maps template (fixed) pixels to input (pre-warped moving) pixels.
    return Affine2D.from_cv(warp, pitch_mm).inverse().compose(init), float(ecc)


def _residual(fixed: _Prepared, moving: _Prepared, t: Affine2D, pitch_mm: float,
              exclude: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Height difference fixed - warped moving (fixed crop frame), robust sigma, and mean |d| on the union."""
    warped = warp_heights(moving.heights, t, fixed.heights.shape, pitch_mm)
    m_valid = warp_mask(moving.valid, t, fixed.heights.shape, pitch_mm)
    diff = np.where(fixed.valid & m_valid, fixed.heights - warped, np.nan)
    region = (fixed.footprint | warp_mask(moving.footprint, t, fixed.heights.shape, pitch_mm)) & ~exclude
    d = diff[region & np.isfinite(diff)]
    if d.size == 0:
        return diff, math.inf, math.inf
    med = float(np.median(d))
    sigma = 1.4826 * float(np.median(np.abs(d - med)))
    return diff, sigma, float(np.mean(np.minimum(np.abs(d), 10.0)))


def _changed(diff: np.ndarray, sigma: float, pitch_mm: float, interior: np.ndarray) -> np.ndarray:
    """Where the substrate's surface changed, inside ``interior`` only: a misregistered outline is not a
    change, and excluding it would lock the misregistration in."""
    thr = max(CHANGE_MIN_MM, NOISE_K * sigma)
    ch = np.isfinite(diff) & (np.abs(diff) > thr) & interior
    ch = cv2.morphologyEx(ch.astype(np.uint8), cv2.MORPH_OPEN, disc_kernel(1))
    return cv2.dilate(ch, disc_kernel(round(CHANGE_DILATE_MM / pitch_mm))).astype(bool)


def _interior(fixed: _Prepared, moving: _Prepared, t: Affine2D, pitch_mm: float) -> np.ndarray:
    """Both footprints' overlap, OUTLINE_MARGIN_MM inside its edge (fixed crop frame)."""
    both = fixed.footprint & warp_mask(moving.footprint, t, fixed.heights.shape, pitch_mm)
    return cv2.erode(both.astype(np.uint8), disc_kernel(round(OUTLINE_MARGIN_MM / pitch_mm))).astype(bool)


def turn_evidence(heights: np.ndarray, footprint: np.ndarray, pitch_mm: float) -> np.ndarray:
    """Pixels whose heights change when the scan turns by PROBE_TURN_DEG about the footprint's centroid: the
    only ones that can show a turn. A turn-symmetric surface (a round base, its crust, the floor of a
    container) looks the same at any turn, except for what depends on the view (the occluded side of a wall,
    a wall's edge sampled at the camera's cross pitch); it stays put in the camera's frame and would pull the
    turn to none at all, whatever the components on it say."""
    c, _ = mask_moments_mm(footprint, pitch_mm)
    shown = np.zeros(heights.shape, bool)
    slope = _slope(heights, pitch_mm)
    for sign in (1.0, -1.0):
        turned = warp_heights(heights, Affine2D.rigid(sign * PROBE_TURN_DEG, c, c), heights.shape, pitch_mm)
        turned = np.where(np.isfinite(turned), turned, 0.0).astype(np.float32)
        # A wall's edge sampled at the cross pitch moves by up to PROBE_EDGE_MM from scan to scan, which
        # changes a steep pixel's height by its slope times that: no sign of a turn.
        tolerance = PROBE_CHANGE_MM + PROBE_EDGE_MM * np.maximum(slope, _slope(turned, pitch_mm))
        shown |= np.abs(heights - turned) > tolerance
    shown &= footprint
    shown = cv2.morphologyEx(shown.astype(np.uint8), cv2.MORPH_OPEN, disc_kernel(1))
    return cv2.dilate(shown, disc_kernel(round(PROBE_DILATE_MM / pitch_mm))).astype(bool)


def _near_unseen(prep: _Prepared, pitch_mm: float) -> np.ndarray:
    """The pixels within UNSEEN_REACH_MM of one the camera did not see, on the item or just beside it. A tall
    item hides its far side from the oblique camera: where the seen surface ends there (the silhouette of its
    top, the rim of a hole over the part of it left in shadow) is fixed in the camera's frame, not the item's,
    and moves over the item as it turns, so it shows a turn that is not there."""
    unseen = (~prep.valid).astype(np.uint8)
    return cv2.dilate(unseen, disc_kernel(round(UNSEEN_REACH_MM / pitch_mm))).astype(bool)


def outline_shows_turn(footprint: np.ndarray, pitch_mm: float) -> bool:
    """Whether a footprint's outline fixes its turn: its mismatch with itself turned about its centroid grows
    with the turn (a slice's corners sweep out area in proportion) instead of staying at the outline's
    pixel noise (a disc, with the sensor's jitter on its edge)."""
    c, _ = mask_moments_mm(footprint, pitch_mm)
    small, large = (
        np.count_nonzero(footprint ^ warp_mask(footprint, Affine2D.rigid(d, c, c), footprint.shape, pitch_mm))
        for d in (PROBE_TURN_DEG / OUTLINE_PROBE_RATIO, PROBE_TURN_DEG))
    return large >= OUTLINE_GROWTH * max(small, 1)


def _slope(heights: np.ndarray, pitch_mm: float) -> np.ndarray:
    """Magnitude of the height gradient, mm per mm."""
    gx = cv2.Sobel(heights, cv2.CV_32F, 1, 0, ksize=3) / (8.0 * pitch_mm)
    gy = cv2.Sobel(heights, cv2.CV_32F, 0, 1, ksize=3) / (8.0 * pitch_mm)
    return np.hypot(gx, gy)


def _refine(fixed: _Prepared, moving: _Prepared, init: Affine2D, pitch_mm: float, fixed_mask: np.ndarray,
            moving_mask: np.ndarray, evidence: tuple[np.ndarray, np.ndarray] | None, keep_turn: bool,
            ) -> tuple[Affine2D, float]:
    """Rigid refinement: ECC on every pixel where the outlines fix the turn (``evidence`` None), else one
    that takes the turn only from the pixels that show it in both scans (``evidence``: turn_evidence of the
    fixed and of the moving crop): ECC on every pixel, then the turn about the fixed
    footprint's centroid that best fits the evidence, then the shift on every pixel again (walls and outlines
    fix it). With too little evidence and
    ``keep_turn`` (``init`` is the caller's estimate, from scans that show more), the turn stays as ``init``
    has it and only the shift is refined."""
    if evidence is None:
        return _ecc_refine(fixed, moving, init, pitch_mm, fixed_mask, moving_mask)
    f_evidence, m_evidence = evidence
    # What shows the turn in both scans: not a new component (fixed only) nor one covered up (moving only).
    shows = moving_mask & m_evidence & warp_mask(f_evidence, init.inverse(), m_evidence.shape, pitch_mm)
    if np.count_nonzero(shows) * pitch_mm**2 < MIN_TURN_EVIDENCE_MM2:
        if keep_turn:
            return _ecc_refine(fixed, moving, init, pitch_mm, fixed_mask, moving_mask, cv2.MOTION_TRANSLATION)
        # Nothing better to go by: every pixel (the view's own detail then favours no turn, the prior).
        return _ecc_refine(fixed, moving, init, pitch_mm, fixed_mask, moving_mask)
    t, ecc = _ecc_refine(fixed, moving, init, pitch_mm, fixed_mask, moving_mask)
    t = _turn_on_evidence(fixed, moving, t, pitch_mm, fixed_mask, shows)
    t_shift, ecc_shift = _ecc_refine(fixed, moving, t, pitch_mm, fixed_mask, moving_mask,
                                     cv2.MOTION_TRANSLATION)
    return (t_shift, ecc_shift) if ecc_shift > 0.0 else (t, ecc)


def _turn_on_evidence(fixed: _Prepared, moving: _Prepared, t: Affine2D, pitch_mm: float,
                      fixed_mask: np.ndarray, shows: np.ndarray) -> Affine2D:
    """``t`` turned about the fixed footprint's centroid by the angle (within TURN_SEARCH_DEG) whose mean
    height mismatch over the evidence pixels ``shows`` (moving crop frame) is least."""
    c_f, _ = mask_moments_mm(fixed.footprint, pitch_mm)
    region = warp_mask(shows, t, fixed.heights.shape, pitch_mm) & fixed_mask
    rows, cols = bbox_slices(region, round(TURN_SEARCH_MARGIN_MM / pitch_mm))
    window = Affine2D.translation(-rows.start * pitch_mm, -cols.start * pitch_mm)
    f_win = fixed.heights[rows, cols]
    shape = f_win.shape

    def cost(theta_deg: float) -> float:
        tt = window.compose(Affine2D.rigid(theta_deg, c_f, c_f)).compose(t)
        warped = warp_heights(moving.heights, tt, shape, pitch_mm)
        m = warp_mask(shows, tt, shape, pitch_mm) & region[rows, cols] & np.isfinite(warped)
        n = np.count_nonzero(m)
        return float(np.mean(np.abs(f_win[m] - warped[m]))) if n else math.inf

    best_deg, best = 0.0, cost(0.0)
    span = TURN_SEARCH_DEG
    for step in TURN_SEARCH_STEPS_DEG:
        centre = best_deg
        for theta in centre + np.arange(-span, span + 0.5 * step, step):
            c = cost(float(theta))
            if c < best:
                best_deg, best = float(theta), c
        span = 2.0 * step
    return Affine2D.rigid(best_deg, c_f, c_f).compose(t)


def register_rigid(fixed_mm: np.ndarray, moving_mm: np.ndarray, pitch_mm: float, *,
                   init: Affine2D | None = None, moving_exclude: np.ndarray | None = None,
                   what: str = "registration") -> Registration:
    """Rigid transform taking the moving scan's frame onto the fixed scan's frame (both system frame).

    ``init``: a known approximate answer, whose turn is kept (the full circle is still searched, to report
    equally good turns); ``moving_exclude``: pixels of the moving scan known to have changed (for instance
    earlier components).
    """
    fp_f = substrate_footprint(fixed_mm, pitch_mm, what=f"{what}: fixed scan")
    fp_m = substrate_footprint(moving_mm, pitch_mm, what=f"{what}: moving scan")
    fixed = _prepare(fixed_mm, fp_f, pitch_mm)
    moving = _prepare(moving_mm, fp_m, pitch_mm)
    to_crop_f = Affine2D.translation(*(-fixed.offset_mm))
    from_crop_m = Affine2D.translation(*moving.offset_mm)

    m_excl = np.zeros(moving.heights.shape, bool)
    if moving_exclude is not None:
        m_excl = moving_exclude[bbox_slices(fp_m, round(CROP_MARGIN_MM / pitch_mm))]
    # The turn the operator most likely left: the caller's estimate, or none at all. It is always a candidate,
    # and ties go to it; the full circle is searched too, so a different turn that fits better is found and
    # an equally good one is reported.
    c_f, _ = mask_moments_mm(fixed.footprint, pitch_mm)
    c_m, _ = mask_moments_mm(moving.footprint, pitch_mm)
    if init is not None:
        prior = to_crop_f.compose(init).compose(from_crop_m)
    else:
        prior = Affine2D.rigid(0.0, c_m, c_f)
    prior_deg = prior.rotation_deg
    candidates = [prior, *_coarse_candidates(fixed, moving, pitch_mm, N_REFINED_CANDIDATES)]
    # Where both outlines fix the turn (a slice's corners, a tray), they outweigh the view's own detail. Where
    # they do not (a round base), only what is not turn-symmetric shows the turn: earlier components on it,
    # its relief's irregularities.
    evidence = None
    if not (outline_shows_turn(fixed.footprint, pitch_mm) and outline_shows_turn(moving.footprint, pitch_mm)):
        evidence = (turn_evidence(fixed.heights, fixed.footprint, pitch_mm) & ~_near_unseen(fixed, pitch_mm),
                    turn_evidence(moving.heights, moving.footprint, pitch_mm) & ~m_excl
                    & ~_near_unseen(moving, pitch_mm))

    refined: list[tuple[float, Affine2D, float]] = []
    for cand in candidates:
        f_excl = warp_mask(m_excl, cand, fixed.heights.shape, pitch_mm)
        t, ecc = _refine(fixed, moving, cand, pitch_mm, fixed.valid & ~f_excl, moving.valid & ~m_excl,
                         evidence, init is not None)
        # Score without the largest change inside the outline (the new component), which costs every
        # candidate the same and would drown the small outline differences that tell a right turn from a
        # wrong one. Only the largest: at a wrong turn, earlier components mismatch too, and must count.
        # When the caller names the changes, the new component is among them: removing a further "largest
        # change" would remove a wrong turn's own mismatch and favour it.
        diff, sigma, _ = _residual(fixed, moving, t, pitch_mm, f_excl)
        change = np.zeros_like(f_excl)
        if moving_exclude is None:
            labels, areas = largest_blobs(_changed(diff, sigma, pitch_mm,
                                                   _interior(fixed, moving, t, pitch_mm)))
            if len(areas) > 1:
                change = labels == int(np.argmax(areas))
        _, sigma_c, score = _residual(fixed, moving, t, pitch_mm, f_excl | change)
        refined.append((score, t, ecc, sigma_c))
    from_prior = refined[0]
    refined.sort(key=lambda r: r[0])
    best_score, _, _, best_sigma = refined[0]
    # A symmetric substrate (a round pizza, an artificial square, a nominal container) fits equally at several
    # turns: nothing in the scans tells them apart, so assume the operator put it back the way it lay.
    floor = NOISE_FLOOR_PER_SIGMA * best_sigma if math.isfinite(best_sigma) else 0.0
    excess = max(best_score - floor, 0.0)
    tolerance = max(TIE_FRACTION * excess, TIE_MM)
    if init is not None:
        # The caller's estimate came from scans that show at least as much as these (the previous stage
        # carries every earlier component, the bare substrate none): it keeps its turn, and this
        # registration only refines it. The others are still judged, to report any equally good ones.
        taken = from_prior
        tolerance += max(taken[0] - best_score, 0.0)
    else:
        taken = min((r for r in refined if r[0] <= best_score + tolerance),
                    key=lambda r: abs(wrap_deg(r[1].rotation_deg - prior_deg)))
    # Other equally good turns, each once: where the scans do not fix the turn, the candidates keep their
    # own, and one within SAME_TURN_DEG of the turn taken is that turn, not a rival.
    ties = [taken]
    for r in refined:
        if r[0] <= best_score + tolerance and all(
                abs(wrap_deg(r[1].rotation_deg - d[1].rotation_deg)) > SAME_TURN_DEG for d in ties):
            ties.append(r)
    _, t, ecc, _ = taken
    alternatives = tuple(round(r[1].rotation_deg, 2) for r in ties[1:])

    changed = warp_mask(m_excl, t, fixed.heights.shape, pitch_mm)
    sigma = math.inf
    for _ in range(N_EXCLUSION_ROUNDS):
        diff, sigma, _ = _residual(fixed, moving, t, pitch_mm, changed)
        changed = changed | _changed(diff, sigma, pitch_mm, _interior(fixed, moving, t, pitch_mm))
        # The moving scan's own view of the change, so neither side's copy of it is compared.
        m_changed = warp_mask(changed, t.inverse(), moving.heights.shape, pitch_mm) | m_excl
        t_new, ecc_new = _refine(fixed, moving, t, pitch_mm, fixed.valid & ~changed,
                                 moving.valid & ~m_changed, evidence, init is not None)
        if ecc_new > 0.0:
            t, ecc = t_new, ecc_new
    diff, sigma, _ = _residual(fixed, moving, t, pitch_mm, changed)

    full = (Affine2D.translation(*fixed.offset_mm).compose(t)
            .compose(Affine2D.translation(*(-moving.offset_mm))))
    changed_full = np.zeros(fixed.full_shape, bool)
    rows, cols = bbox_slices(fp_f, round(CROP_MARGIN_MM / pitch_mm))
    changed_full[rows, cols] = changed
    return Registration(full, ecc, sigma, changed_full, len(ties), alternatives, prior_deg)
