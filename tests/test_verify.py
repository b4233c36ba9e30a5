"""Candidate verification (posereg.methods.verify): surface distances, batched ICP, dedup, silhouette."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from posereg.bop.types import ObjectModel
from posereg.geometry.clouds import target_cloud
from posereg.geometry.render import DepthRenderer
from posereg.geometry.surface import SurfaceCache, SurfaceDistance, SurfaceGrid, sample_surface, surface_cloud
from posereg.geometry.transforms import axis_angle, diameter_of, euler_zyx, rotation_error_deg
from posereg.methods.base import RegistrationMethod, RegistrationResult, View
from posereg.methods.refine import Verified
from posereg.methods.verify import (
    MaskPull,
    Silhouette,
    align_batch,
    distinct,
    surface_fitness,
    to_model_frame,
)
from posereg.synth.objects import make_object

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture(scope="module")
def square() -> np.ndarray:
    """Samples of the square z = 0, 0 ≤ x, y ≤ 100 mm on a 1 mm grid (101², 3)."""
    g = np.arange(101.0)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)


def test_to_model_frame_inverts_the_pose():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(5, 3)) * 50  # (5, 3) model frame
    poses = np.stack([pose(euler_zyx(*rng.uniform(-3, 3, 3)), rng.normal(size=3) * 100) for _ in range(3)])
    cam = np.stack([P @ T[:3, :3].T + T[:3, 3] for T in poses])  # (3, 5, 3)
    for h in range(3):
        np.testing.assert_allclose(to_model_frame(cam[h], poses[h : h + 1])[0], P, atol=1e-9)


def test_surface_distance_and_fitness_match_hand_values(square):
    surface = SurfaceDistance(square)
    pts = np.array([[50, 50, 3.0], [50, 50, -7.0], [130, 50, 0.0], [20, 80, 12.0]])  # model = camera frame
    c, d = surface.closest(pts)
    np.testing.assert_allclose(d, [3.0, 7.0, 30.0, 12.0], atol=1e-4)
    np.testing.assert_allclose(c[2], [100, 50, 0], atol=1e-4)
    inliers, spread = surface_fitness(surface, pts, np.eye(4)[None], 10.0)
    assert inliers[0] == pytest.approx(0.5)  # 3 and 7 mm are within 10 mm; 30 and 12 are not
    assert spread[0] == pytest.approx((3 + 7 + 10 + 10) / 4, abs=1e-4)  # truncated at tau
    # a pose moves the points into the model frame: lifting the square by 3 mm puts (50, 50, 3) on it
    _, d_up = surface.closest(to_model_frame(pts[:1], pose(np.eye(3), [0, 0, 3.0])[None]))
    assert d_up[0, 0] == pytest.approx(0.0, abs=1e-4)


def test_surface_grid_is_the_exact_distance_up_to_a_cell(square):
    """The lookup's distance is the exact one to some sample: never below the nearest, at most a cell
    diagonal above it; beyond the margin there is no correspondence."""
    grid, exact = SurfaceGrid(square, margin_mm=40.0), SurfaceDistance(square)
    assert np.prod(grid.shape) <= (1 << 18) * 1.05 and grid.cell == pytest.approx(2.15, abs=0.01)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-30, -30, -35], [130, 130, 35], size=(2000, 3))  # (2000, 3) inside the grid
    c, d = grid.closest(pts)
    _, d_exact = exact.closest(pts)
    np.testing.assert_allclose(d, np.linalg.norm(c - pts, axis=1), atol=1e-9)
    assert (d >= d_exact - 1e-4).all() and (d <= d_exact + grid.cell * np.sqrt(3) + 1e-4).all()
    assert np.median(d - d_exact) < 0.2 * grid.cell
    _, d_hand = grid.closest(np.array([[50, 50, 3.0], [130, 50, 0.0], [50, 50, 45.0], [200, 50, 0.0]]))
    assert d_hand[0] == pytest.approx(3.0, abs=grid.cell) and d_hand[1] == pytest.approx(30.0, abs=grid.cell)
    assert np.isinf(d_hand[2:]).all()  # 45 mm above (margin + more than a cell), 100 mm beyond: outside


@pytest.mark.parametrize(("lookup", "deg", "mm"), [("kd-tree", 2.0, 3.0), ("grid", 3.0, 4.0)])
def test_align_batch_recovers_the_pose_from_every_nearby_start(lookup, deg, mm):
    """Point-to-plane from 15° and 10–16 mm off to within deg and mm; the grid's correspondences are the
    samples nearest the cells' centres (cells ≈ 3 mm here), hence its looser bound (finer stages follow)."""
    model_mesh = make_object("drill", 200.0, np.random.default_rng(1))
    V, F = np.asarray(model_mesh.vertices), np.asarray(model_mesh.faces)
    model = ObjectModel(1, V, F, diameter_of(V))
    R, t = euler_zyx(-1.0, 0.5, 0.8), np.array([30.0, -20.0, 700.0])
    depth, label = DepthRenderer(K, 640, 480).render([(V, F)], [(R, t)])
    Y = target_cloud(depth, label == 0, K, model.size, np.random.default_rng(0)).astype(np.float64)
    starts = np.stack(
        [
            pose(axis_angle(ax, np.radians(15.0)) @ R, t + off)
            for ax, off in [([1, 0, 0], [10, 0, 0]), ([0, 1, 0], [0, -10, 5]), ([0.3, 0.2, 1], [0, 0, -15])]
        ]
    )  # (3, 4, 4), 15° and 10–16 mm off
    cloud = surface_cloud(model, 200.0 / 40, 5000, 0)  # 5 mm spacing
    samples, normals = np.asarray(cloud.points), np.asarray(cloud.normals)
    surface = SurfaceDistance(samples) if lookup == "kd-tree" else SurfaceGrid(samples, margin_mm=40.0)
    out = align_batch(surface, normals, Y[:128], starts, (40.0, 20.0), 6)
    for T in out:
        assert rotation_error_deg(T[:3, :3], R) < deg
        assert np.linalg.norm(T[:3, 3] - t) < mm
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    # a start with no scene point within the distance keeps its pose
    far = pose(np.eye(3), [5000.0, 0.0, 0.0])[None]
    np.testing.assert_array_equal(align_batch(surface, normals, Y, far, (20.0,), 3), far)


def test_align_batch_on_one_plane_fixes_the_offset_and_leaves_the_free_motions(square):
    """A view of a single face constrains only the distance along its normal and the two tilts: the step
    recovers those and does not invent a slide or a turn within the plane (the damped directions)."""
    normals = np.tile([0.0, 0.0, 1.0], (len(square), 1))
    true = pose(axis_angle([1.0, 0.5, 0.0], np.radians(2.0)), [0.0, 0.0, 5.0])  # tilted 2°, 5 mm up
    scene = square[::7] @ true[:3, :3].T + true[:3, 3]  # (≈1458, 3) camera frame
    start = pose(np.eye(3), [3.0, -2.0, 0.0])[None]  # slid 3.6 mm within the plane, 5 mm low, not tilted
    for surface in (SurfaceDistance(square), SurfaceGrid(square, margin_mm=20.0)):
        T = align_batch(surface, normals, scene, start, (20.0,), 10)[0]
        # every scene point back on the plane z = 0 of the model
        np.testing.assert_allclose(to_model_frame(scene, T[None])[0][:, 2], 0.0, atol=0.05)
        n_cam = T[:3, :3] @ [0.0, 0.0, 1.0]
        assert np.degrees(np.arccos(n_cam @ true[:3, :3][:, 2])) < 0.05  # the tilt is recovered
        # in-plane: the slide stays the start's (up to the tilt's lever arm), the turn about the normal ~0
        assert np.linalg.norm(T[:2, 3] - [3.0, -2.0]) < 0.5
        z_turn = np.degrees(np.arctan2(T[1, 0] - T[0, 1], T[0, 0] + T[1, 1]))
        assert abs(z_turn) < 0.2


def test_align_batch_leaves_the_turn_about_a_fixed_axis(square):
    """An elliptic cylinder (5 % wider in x) started 20° turned about its axis, 5° tilted and 6 mm off: depth
    turns it back (the ellipse shows); with that axis fixed the tilt and offset are recovered as before and
    the turn stays 20° (break it: an unprojected step turns it back here too)."""
    mesh = trimesh.creation.cylinder(radius=30.0, height=100.0, sections=128)
    mesh.apply_scale([1.05, 1.0, 1.0])
    cloud = surface_cloud(
        ObjectModel(1, np.asarray(mesh.vertices), np.asarray(mesh.faces), 120.0), 1.0, 6000, 0
    )
    samples, normals = np.asarray(cloud.points), np.asarray(cloud.normals)
    true = pose(axis_angle([1.0, 0.2, 0.0], 0.9), [20.0, -10.0, 600.0])
    scene = samples[::3] @ true[:3, :3].T + true[:3, 3]  # (2000, 3) camera frame, every side seen
    turned = pose(axis_angle([0.0, 0.0, 1.0], np.radians(20.0)), [0.0, 0.0, 0.0])
    tilt = pose(axis_angle([1.0, 0.0, 0.0], np.radians(5.0)), [4.0, -3.0, 3.0])
    start = (true @ tilt @ turned)[None]
    surface = SurfaceDistance(samples)

    def turn_and_tilt(T: np.ndarray) -> tuple[float, float]:
        dR = true[:3, :3].T @ T[:3, :3]
        tilt_deg = np.degrees(np.arccos(np.clip(dR[2, 2], -1.0, 1.0)))  # the axis's own error
        return np.degrees(np.arctan2(dR[1, 0] - dR[0, 1], dR[0, 0] + dR[1, 1])), tilt_deg

    free = align_batch(surface, normals, scene, start, (30.0, 10.0), 30)[0]
    fixed = align_batch(surface, normals, scene, start, (30.0, 10.0), 30, fixed_axes=np.array([[0.0, 0, 1]]))[
        0
    ]
    assert abs(turn_and_tilt(free)[0]) < 1.0 and turn_and_tilt(free)[1] < 0.5
    turn, tilt_deg = turn_and_tilt(fixed)
    assert abs(turn - 20.0) < 0.5 and tilt_deg < 0.5
    # the axis's position is recovered too: the scene's centroid lands on the model's axis
    c = to_model_frame(scene, fixed[None])[0].mean(0)
    assert np.linalg.norm(c[:2] - samples[::3].mean(0)[:2]) < 0.5


def test_align_batch_with_an_l1_floor_shrugs_off_far_pairs(square):
    """A tenth of the scene points float 15 mm above the face (inside the 20 mm gate: a neighbour's surface,
    mask-edge pixels): least squares lifts the pose by their mean share, 1.5 mm; reweighted as an L1 cost
    (floor 2 mm) they weigh 1/15 against the face's 1/2 and the pose stays within 0.3 mm."""
    normals = np.tile([0.0, 0.0, 1.0], (len(square), 1))
    scene = square[::7] + [0.0, 0.0, 5.0]  # (≈1458, 3) the face 5 mm up: the true offset
    scene[::10, 2] += 15.0  # every tenth point off the face
    start = pose(np.eye(3), [0.0, 0.0, 2.0])[None]
    surface = SurfaceDistance(square)
    l2 = align_batch(surface, normals, scene, start, (20.0,), 10)[0]
    l1 = align_batch(surface, normals, scene, start, (20.0,), 10, l1_floor=2.0)[0]
    assert abs(l2[2, 3] - 5.0) > 1.2
    assert abs(l1[2, 3] - 5.0) < 0.3
    with pytest.raises(ValueError, match="l1_floor"):  # the mask pull only comes as an L1 cost
        align_batch(surface, normals, scene, start, (20.0,), 1, MaskPull(None, square[:1], normals[:1]))


def test_distinct_drops_near_duplicates_in_order():
    R = euler_zyx(0.3, 0.2, 0.1)
    a = pose(R, [0, 0, 500.0])
    near = pose(axis_angle([0, 0, 1], np.radians(3.0)) @ R, [2.0, 0, 500.0])  # 3°, 2 mm
    turned = pose(axis_angle([0, 0, 1], np.radians(20.0)) @ R, [0, 0, 500.0])
    shifted = pose(R, [0, 0, 520.0])  # 20 mm > 5 % of 100
    assert distinct(np.stack([a, near, turned, shifted, a]), diameter=100.0) == [0, 2, 3]


@pytest.fixture(scope="module")
def half_hidden_bar():
    """A 120 × 40 × 30 mm bar on the optical axis at 700 mm seen from above, its x < 0 half behind a plate at
    500 mm, a wall at 1000 mm behind everything. Returns the model, its true pose, the view and a pose slid
    60 mm along the bar that puts the bar's hidden half where the camera saw the wall."""
    bar = trimesh.creation.box((120.0, 40.0, 30.0))
    plate = trimesh.creation.box((400.0, 600.0, 2.0))
    wall = trimesh.creation.box((3000.0, 3000.0, 2.0))
    V, F = np.asarray(bar.vertices), np.asarray(bar.faces)
    model = ObjectModel(1, V, F, diameter_of(V))
    true, slid = pose(np.eye(3), [0.0, 0.0, 700.0]), pose(np.eye(3), [60.0, 0.0, 700.0])
    depth, label = DepthRenderer(K, 640, 480).render(
        [(V, F), (plate.vertices, plate.faces), (wall.vertices, wall.faces)],
        [(np.eye(3), true[:3, 3]), (np.eye(3), [-200.0, 0.0, 500.0]), (np.eye(3), [0.0, 0.0, 1000.0])],
    )
    return model, true, slid, View(depth, label == 0, K)


def test_silhouette_ignores_hidden_parts_and_penalises_what_leaves_the_mask(half_hidden_bar):
    model, true, slid, view = half_hidden_bar
    assert 0.3 < view.mask.mean() * 640 * 480 / (0.5 * 120 * 40 * (572.0 / 685.0) ** 2) < 1.7  # half the top
    samples, normals = sample_surface(model, 4000, 0)
    away = pose(np.eye(3), [-150.0, 0.0, 700.0])  # wholly behind the plate: nothing to judge
    poses = np.stack([true, slid, away])  # (3, 4, 4)
    e_true, e_slid, e_away = Silhouette(view, 20.0, 5.0).excess(samples, normals, poses)
    assert e_true < 0.02  # the hidden half lands on the plate, in front of it: no penalty
    # slid: of the visible top face x ∈ [0, 120], the half beyond x = 60 lands ≥ 5 px off the mask on the wall
    assert 0.4 < e_slid < 0.6
    assert e_away == 1.0
    # a tolerance wider than the slide (100 px) charges it a fraction
    assert Silhouette(view, 20.0, 100.0).excess(samples, normals, slid[None])[0] < e_slid / 2


def test_free_space_charges_a_surface_in_front_of_the_observed_depth_only(half_hidden_bar):
    model, true, _, view = half_hidden_bar
    samples, normals = sample_surface(model, 4000, 0)
    sil = Silhouette(view, 20.0, 5.0)
    # the bar's top is at 685 mm; brought 30 mm nearer it stands 10 mm past the 20 mm slack: half the charge,
    # 60 mm nearer the whole charge; pushed 30 mm back it hides behind what the camera saw: no charge
    moved = [pose(np.eye(3), [0.0, 0.0, 700.0 + dz]) for dz in (0.0, -30.0, -60.0, 30.0)]
    f_true, f_near, f_nearer, f_back = sil.free_space(samples, normals, np.stack(moved), inset_px=3.0)
    assert f_true < 0.01 and f_back < 0.01
    assert 0.35 < f_near < 0.65 and f_nearer > 0.95
    # only mask pixels inside the inset count: the rim of the mask, where depth and mask disagree, does not
    assert sil.free_space(samples, normals, moved[2][None], inset_px=1e6)[0] == 0.0


def test_refine_with_the_view_rejects_a_pose_that_only_fits_the_visible_points(half_hidden_bar):
    """Both poses put every target point on the bar: their truncated distances differ by a fraction of a
    millimetre (0.58 vs 0.69 mm, the samples' spacing), while the view shows that the slid one would cover
    the wall beside the mask. (That the silhouette alone decides such a case: tests/test_view_terms.py.)"""
    model, true, slid, view = half_hidden_bar
    y = target_cloud(view.depth_mm, view.mask, K, model.size, np.random.default_rng(0))

    class SlidFirst(RegistrationMethod):
        def register(self, model, target, init=None, view=None):
            return RegistrationResult(slid[:3, :3], slid[:3, 3], 0.5, candidates=np.stack([slid, true]))

    trunc = surface_fitness(SurfaceCache().index(model), y, np.stack([slid, true]), 10.0)[1]
    assert np.all(trunc < 1.0) and abs(trunc[0] - trunc[1]) < 0.3, trunc  # mm
    res = Verified(SlidFirst()).register(model, y, None, view)
    # to the mask's resolution: a pixel at the visible end, 60 mm from the centre, is 1.2 mm there (1.15°)
    assert np.linalg.norm(res.t - true[:3, 3]) < 2.0 and rotation_error_deg(res.R, np.eye(3)) < 1.2


def test_the_no_view_icp_runs_only_without_a_view(half_hidden_bar):
    """``no_view_icp`` (``make_method(icp=...)``) picks the Open3D ICP that ends refinement when no view is
    known; with one, the mask-aware alignment is the last stage and both settings give the same pose."""
    model, true, _, view = half_hidden_bar
    y = target_cloud(view.depth_mm, view.mask, K, model.size, np.random.default_rng(0))
    start = pose(np.eye(3), true[:3, 3] + [3.0, -2.0, 4.0])

    class Fixed(RegistrationMethod):
        def register(self, model, target, init=None, view=None):
            return RegistrationResult(start[:3, :3], start[:3, 3], 0.5)

    point, plane = (Verified(Fixed(), no_view_icp=mode) for mode in ("point", "plane"))
    a, b = point.register(model, y, None, view), plane.register(model, y, None, view)
    np.testing.assert_array_equal(a.transformation, b.transformation)
    a, b = point.register(model, y), plane.register(model, y)
    assert not np.array_equal(a.transformation, b.transformation)


def test_a_view_whose_parts_do_not_fit_is_refused():
    from posereg.errors import PoseregError

    depth = np.zeros((48, 64))
    View(depth, np.zeros((48, 64), bool), K)  # fits
    with pytest.raises(PoseregError, match="do not fit"):
        View(depth, np.zeros((64, 48), bool), K)
    with pytest.raises(PoseregError, match="do not fit"):
        View(depth, np.zeros((48, 64), bool), K[:2])


def test_mask_pull_pins_a_slide_that_the_depth_leaves_free(half_hidden_bar):
    """Seen from above, the bar's visible half is one face: a slide along it fits the depth as well as the
    truth, so point-to-plane alignment keeps it (damped). The mask does not fit it: pulling the visible
    samples that land off the mask back onto it recovers the pose, to the mask's resolution (a pixel is
    1.2 mm at 700 mm)."""
    model, true, _, view = half_hidden_bar
    y = target_cloud(view.depth_mm, view.mask, K, model.size, np.random.default_rng(0))
    cache = SurfaceCache()
    index, normals = cache.index(model), np.asarray(cache.get(model).normals)
    samples, sample_normals = sample_surface(model, 2000, 0)
    sil = Silhouette(view, 20.0, 5.0)
    pull = MaskPull(sil, samples, sample_normals)
    for slide in ([6.0, -3.0, 0.0], [0.0, -4.0, 0.0], [3.0, 3.0, 0.0], [8.0, 0.0, 0.0]):
        start = pose(np.eye(3), true[:3, 3] + slide)[None]
        depth_only = align_batch(index, normals, y, start, (20.0,), 10)[0]
        pulled = align_batch(index, normals, y, start, (20.0,), 10, pull, 2.0)[0]
        assert np.linalg.norm(depth_only[:3, 3] - true[:3, 3]) > 0.7 * np.linalg.norm(slide)  # it stays
        assert np.linalg.norm(pulled[:3, 3] - true[:3, 3]) < 1.8, slide
        assert rotation_error_deg(pulled[:3, :3], np.eye(3)) < 1.2, slide
        before, after = sil.excess(samples, sample_normals, np.stack([start[0], pulled]))
        assert after < before / 3
    # slid towards the plate, the bar's end goes behind it: nothing leaves the mask, nothing is pulled
    start = pose(np.eye(3), true[:3, 3] + [-4.0, 0.0, 0.0])[None]
    assert sil.excess(samples, sample_normals, start)[0] < 0.02
