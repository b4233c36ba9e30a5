"""Classical registration methods (icp, fgr, ransac, ppf), ICP refinement and the method registry.

A procedural, asymmetric object (posereg.synth) is ray-cast at a known pose; its target cloud is built
exactly as for every method (posereg.geometry.clouds.target_cloud), and the methods must recover the pose.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from posereg._open3d import o3d
from posereg.bop.types import ObjectModel
from posereg.errors import PoseregError
from posereg.geometry.clouds import target_cloud
from posereg.geometry.render import DepthRenderer
from posereg.geometry.transforms import axis_angle, diameter_of, euler_zyx, rotation_error_deg, transform
from posereg.methods.base import RegistrationMethod, RegistrationResult
from posereg.methods.confidence import Confidence
from posereg.methods.config import VerifyConfig
from posereg.methods.fgr import FGRMethod
from posereg.methods.global_features import FPFHParams
from posereg.methods.icp import ICPMethod
from posereg.methods.ransac import RANSACMethod
from posereg.methods.refine import Verified
from posereg.methods.registry import LEARNED, METHODS, make_method
from posereg.synth.objects import make_object

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])
W, H = 640, 480
T_GT = np.array([30.0, -20.0, 700.0])


@pytest.fixture(scope="module")
def drill() -> ObjectModel:
    mesh = make_object("drill", 200.0, np.random.default_rng(1))
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    return ObjectModel(1, V, F, diameter_of(V))


def view(model: ObjectModel, R: np.ndarray, t: np.ndarray = T_GT) -> np.ndarray:
    """Target cloud (N, 3) mm of ``model`` rendered at (R, t)."""
    depth, label = DepthRenderer(K, W, H).render([(model.vertices, model.faces)], [(R, t)])
    return target_cloud(depth, label == 0, K, model.size, np.random.default_rng(0))


def errors(res: RegistrationResult, R: np.ndarray, t: np.ndarray = T_GT) -> tuple[float, float]:
    return rotation_error_deg(res.R, R), float(np.linalg.norm(res.t - t))


def perturbed(R: np.ndarray, t: np.ndarray, deg: float, mm: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = axis_angle([1.0, 1.0, 0.3], np.radians(deg)) @ R
    T[:3, 3] = t + mm * np.array([0.6, -0.64, 0.48])  # |offset| = mm
    return T


def assert_rigid(res: RegistrationResult) -> None:
    assert res.R.shape == (3, 3) and res.t.shape == (3,)
    np.testing.assert_allclose(res.R @ res.R.T, np.eye(3), atol=1e-6)
    assert np.linalg.det(res.R) == pytest.approx(1.0, abs=1e-6)
    assert 0.0 <= res.score <= 1.0


def test_icp_from_near_init_recovers_pose(drill):
    R = euler_zyx(0.4, -0.3, 0.2)
    init = perturbed(R, T_GT, 10.0, 12.0)
    res = ICPMethod().register(drill, view(drill, R), init)
    rot, trans = errors(res, R)
    assert rot < 2.0 and trans < 5.0, (rot, trans)
    assert res.fitness > 0.9  # scene points within the last stage's distance of the model
    assert set(res.timings) == {"model", "register"}


def test_icp_without_init_starts_from_the_centroid():
    # Centroid init + identity rotation: from a pose 20° from the identity ICP converges on a jug.
    mesh = make_object("jug", 200.0, np.random.default_rng(1))
    jug = ObjectModel(2, np.asarray(mesh.vertices), np.asarray(mesh.faces), diameter_of(mesh.vertices))
    R = axis_angle([0.0, 1.0, 0.2], np.radians(20.0))
    res = ICPMethod().register(jug, view(jug, R))
    rot, trans = errors(res, R)
    assert rot < 2.0 and trans < 5.0, (rot, trans)
    # without the depth offset the centroid init stops short of the object's centre and fails here
    res0 = ICPMethod(depth_offset_rel=0.0).register(jug, view(jug, R))
    assert errors(res0, R)[1] > 5.0


def test_icp_from_every_rotation_hypothesis_reaches_a_far_pose(drill):
    # 153° from the identity: one start falls into a wrong basin, one of the 24 cube-group starts does not
    R = euler_zyx(2.0, 1.0, -2.5)
    Y = view(drill, R)
    single = ICPMethod().register(drill, Y)
    assert errors(single, R)[0] > 30.0
    multi = make_method("icp", hypotheses=24)
    assert isinstance(multi, ICPMethod) and len(multi.rotations) == 24
    res = multi.register(drill, Y)
    assert_rigid(res)
    assert res.candidates.shape == (24, 4, 4)
    np.testing.assert_allclose(res.candidates[0], res.transformation)  # the best-fitting one first
    rot, trans = errors(res, R)
    assert rot < 3.0 and trans < 5.0, (rot, trans)
    # refinement verifies all 24 and finishes the right one
    fine = make_method("icp+icp", hypotheses=24).register(drill, Y)
    rot, trans = errors(fine, R)
    assert rot < 1.0 and trans < 2.0, (rot, trans)


def test_ransac_from_no_init_then_icp_recovers_pose(drill):
    R = euler_zyx(2.0, 1.0, -2.5)  # a large rotation: 153° from the identity
    Y = view(drill, R)
    coarse = RANSACMethod().register(drill, Y)
    assert_rigid(coarse)
    rot, trans = errors(coarse, R)
    assert rot < 30.0 and trans < 30.0, (rot, trans)  # inside ICP's basin
    assert coarse.score > 0.3  # inlier fraction of the scene at one feature voxel
    m = coarse.matches
    assert m.ndim == 2 and m.shape[1] == 2 and len(m) >= 3
    assert m[:, 1].min() >= 0 and m[:, 1].max() < len(Y)  # indices into the target cloud
    pts = coarse.match_points  # (K, 2, 3): model point, target point
    assert pts.shape == (len(m), 2, 3)
    np.testing.assert_allclose(pts[:, 1], Y[m[:, 1]], atol=1e-4)
    # the matches are RANSAC's inliers: within its distance (one feature voxel, 5 mm here) at its pose
    assert np.linalg.norm(transform(pts[:, 0], coarse.R, coarse.t) - pts[:, 1], axis=1).max() < 5.0 + 1e-6
    fine = make_method("ransac+icp").register(drill, Y)
    rot, trans = errors(fine, R)
    assert rot < 2.0 and trans < 5.0, (rot, trans)
    assert set(fine.timings) == {"features", "register", "icp"}
    assert fine.match_points.shape == pts.shape  # refinement keeps the coarse method's matches


def test_ransac_is_deterministic_under_its_seed(drill):
    Y = view(drill, euler_zyx(2.0, 1.0, -2.5))
    a = RANSACMethod(seed=3).register(drill, Y)
    b = RANSACMethod(seed=3).register(drill, Y)
    np.testing.assert_array_equal(a.transformation, b.transformation)


def test_fgr_is_deterministic_under_its_seed(drill):
    """FGR samples tuples with Open3D's global generator: other random draws in between must not matter."""
    Y = view(drill, euler_zyx(2.0, 1.0, -2.5))
    a = FGRMethod(seed=3).register(drill, Y)
    o3d.utility.random.seed(12345)
    RANSACMethod(seed=7).register(drill, Y)  # consumes the global generator
    b = FGRMethod(seed=3).register(drill, Y)
    np.testing.assert_array_equal(a.transformation, b.transformation)


def test_fgr_returns_a_rigid_pose_with_matches(drill):
    Y = view(drill, euler_zyx(0.4, -0.3, 0.2))
    res = FGRMethod().register(drill, Y)
    assert_rigid(res)
    assert res.matches.shape[1] == 2 and np.all(res.matches[:, 1] < len(Y))
    assert res.fitness == res.score


class FixedPose(RegistrationMethod):
    """Returns one given pose: a coarse method with a known error."""

    name = "fixed"

    def __init__(self, T: np.ndarray):
        self.T = T

    def register(self, model, target, init=None, view=None):
        return RegistrationResult(R=self.T[:3, :3], t=self.T[:3, 3], score=0.1, timings={"network": 0.5})


@pytest.mark.parametrize("mode", ["point", "plane"])
def test_refine_improves_a_perturbed_pose(drill, mode):
    R = euler_zyx(-1.0, 0.5, 0.8)
    Y = view(drill, R)
    T0 = perturbed(R, T_GT, 6.0, 10.0)
    res = Verified(FixedPose(T0), no_view_icp=mode).register(drill, Y)
    rot, trans = errors(res, R)
    assert rot < 1.5 and trans < 3.0, (rot, trans)
    assert res.timings["network"] == 0.5 and res.timings["icp"] > 0.0
    assert res.fitness > 0.9
    # +icp scores the calibrated probability that its pose is right, from the pose's evidence
    assert res.score == Confidence.shipped()(res.evidence) and 0.0 < res.score < 1.0
    assert set(res.evidence) == {
        "fitness",
        "distance",
        "silhouette",
        "free_space",
        "colour",
        "gap",
        "support",
    }
    # the refined pose explains the scene: median point-to-GT-model distance ~ the cloud's own noise
    back = transform(Y, res.R.T, -res.R.T @ res.t)  # target in the model frame at the estimate
    gt_back = transform(Y, R.T, -R.T @ T_GT)
    assert np.median(np.linalg.norm(back - gt_back, axis=1)) < 3.0


def test_classical_methods_and_refinement_score_their_fitness(drill):
    """score is the confidence in the pose; every classical method reports its fitness, +icp the
    calibrated probability that its pose is right (methods/confidence.py)."""
    R = euler_zyx(-1.0, 0.5, 0.8)
    Y = view(drill, R)
    near = perturbed(R, T_GT, 6.0, 10.0)
    for method, init in (
        (ICPMethod(), near),
        (ICPMethod(hypotheses=24), None),
        (FGRMethod(), None),
        (RANSACMethod(), None),
    ):
        res = method.register(drill, Y, init)
        assert res.score == res.fitness and 0.0 < res.score <= 1.0, method.name
    res = Verified(FixedPose(near)).register(drill, Y)
    assert res.score == Confidence.shipped()(res.evidence) and res.fitness == res.evidence["fitness"]


def test_refine_verifies_ranked_candidates(drill):
    """A method whose best-ranked pose is a flip but whose 2nd candidate is near the truth: ICP from one
    candidate stays at the flip, ICP verifying two recovers the pose (higher ICP fitness wins)."""
    R = euler_zyx(-1.0, 0.5, 0.8)
    Y = view(drill, R)
    flip = perturbed(axis_angle([0.0, 0.0, 1.0], np.pi) @ R, T_GT, 0.0, 0.0)  # 180° about the view axis
    near = perturbed(R, T_GT, 6.0, 10.0)

    class Ranked(FixedPose):
        def register(self, model, target, init=None, view=None):
            res = super().register(model, target, init)
            res.candidates = np.stack([flip, near])  # (2, 4, 4) best first, the pose itself first
            return res

    one = Verified(Ranked(flip), candidates=1).register(drill, Y)
    two = Verified(Ranked(flip), candidates=2).register(drill, Y)
    assert errors(one, R)[0] > 90.0
    rot, trans = errors(two, R)
    assert rot < 1.5 and trans < 3.0, (rot, trans)
    assert two.fitness > one.fitness
    # the evidence's gap: no rival with one start (1.0); with two, how much worse the flip ranks than the pick
    assert one.evidence["gap"] == 1.0 and 0.0 < two.evidence["gap"] < 1.0
    assert two.score > one.score  # the calibrated score prefers the verified pose
    with pytest.raises(ValueError, match="candidates"):
        Verified(Ranked(flip), candidates=0)


def test_refine_aligns_near_duplicate_candidates_once(drill, monkeypatch):
    import posereg.methods.refine as refine

    R = euler_zyx(-1.0, 0.5, 0.8)
    near = perturbed(R, T_GT, 6.0, 10.0)
    twin = perturbed(R, T_GT, 7.0, 10.5)  # 1° and 0.5 mm from `near`: the same basin
    flip = perturbed(axis_angle([0.0, 0.0, 1.0], np.pi) @ R, T_GT, 0.0, 0.0)
    starts = []
    real = refine.align_batch

    def counted(s, n, p, st, *a, **k):
        starts.append(len(st))
        return real(s, n, p, st, *a, **k)

    monkeypatch.setattr(refine, "align_batch", counted)

    class Ranked(FixedPose):
        def register(self, model, target, init=None, view=None):
            res = super().register(model, target, init)
            res.candidates = np.stack([near, twin, flip])  # (3, 4, 4)
            return res

    res = Verified(Ranked(near), candidates=3).register(drill, view(drill, R))
    assert starts[0] == 2  # the coarse stage aligned `near` and `flip`, not the twin
    rot, trans = errors(res, R)
    assert rot < 1.5 and trans < 3.0, (rot, trans)


def test_refine_keeps_batches_batched(drill):
    R = euler_zyx(-1.0, 0.5, 0.8)
    Y = view(drill, R)
    calls = []

    class Batched(FixedPose):
        def register_batch(self, models, targets, inits=None, views=None):
            calls.append(len(models))
            return super().register_batch(models, targets, inits)

    out = Verified(Batched(perturbed(R, T_GT, 5.0, 5.0))).register_batch([drill, drill], [Y, Y])
    assert calls == [2] and len(out) == 2
    assert all(errors(r, R)[0] < 1.5 for r in out)


def test_fpfh_voxel_follows_diameter_and_scene_spacing():
    p = FPFHParams(voxel_rel=1 / 40)
    assert p.voxel(200.0) == pytest.approx(5.0)
    assert p.voxel(200.0, spacing=4.0) == pytest.approx(5.0)  # finer spacing: the diameter's voxel
    assert p.voxel(200.0, spacing=6.0) == pytest.approx(5.0 * np.sqrt(2))  # one √2 step up
    assert p.voxel(200.0, spacing=10.0) == pytest.approx(10.0)  # two steps (exactly reached)


def test_registry_builds_every_classical_method_and_refinement():
    assert {"dcp-mn", "icp", "fgr", "ransac", "ppf"} <= set(METHODS)
    assert isinstance(make_method("icp"), ICPMethod)
    assert isinstance(make_method("fgr"), FGRMethod)
    r = make_method("ransac", seed=7)
    assert isinstance(r, RANSACMethod) and r.seed == 7
    refined = make_method("ransac+icp")
    assert (
        isinstance(refined, Verified)
        and isinstance(refined.method, RANSACMethod)
        and refined.no_view_icp == "point"
    )
    assert refined.max_distance_mm == 20.0 and refined.name == "ransac+icp"
    plane = make_method("fgr", icp="plane")
    assert isinstance(plane, Verified) and plane.no_view_icp == "plane" and plane.name == "fgr+icp-plane"


def test_registry_names_are_the_one_list():
    """The registry's names are the CLI's, and a learned method exists for every network type."""
    from posereg.methods.options import MethodSettings
    from posereg.networks.config import MODEL_TYPES
    from posereg.settings import fields

    assert set(LEARNED) == set(MODEL_TYPES)
    (help_text,) = [f.help for f in fields(MethodSettings) if f.name == "method"]
    assert all(f" {name} " in f" {help_text} " for name in METHODS), help_text


def test_refinement_reads_its_constants_from_the_config():
    cfg = VerifyConfig()
    assert cfg.coarse_distances_mm == (40.0, 20.0) and cfg.rank_cap_mm == 10.0
    assert cfg.pull_weight == 8.0  # the ranking's rate: silhouette weight 4 × cap 10 mm / radius 5 px
    assert replace(cfg, silhouette_weight=2.0).pull_weight == 4.0
    assert replace(cfg, max_distance_mm=10.0).coarse_distances_mm == (20.0, 10.0)
    refined = Verified(FixedPose(np.eye(4)), config=replace(cfg, keep=5, max_distance_mm=15.0))
    assert refined.keep == 5 and refined.max_distance_mm == 15.0
    assert make_method("ransac", icp="point", icp_keep=4).config == replace(cfg, keep=4)
    with pytest.raises(ValueError, match="keep"):
        replace(cfg, keep=0)


def test_registry_rejects_bad_requests(tmp_path):
    with pytest.raises(PoseregError, match="unknown method 'sift'"):
        make_method("sift")
    with pytest.raises(PoseregError, match="needs a trained checkpoint"):
        make_method("idam-mn")
    missing = tmp_path / "run" / "best.pt"
    with pytest.raises(PoseregError, match=f"{missing}: checkpoint not found"):
        make_method("dcp-mn", checkpoint=missing)
    with pytest.raises(PoseregError, match="apply only to learned methods"):
        make_method("ransac", hypotheses=24)
    with pytest.raises(PoseregError, match="hypotheses must be one of"):
        make_method("icp", hypotheses=12)
    with pytest.raises(PoseregError, match="--icp must be one of"):
        make_method("icp", icp="sideways")
    with pytest.raises(PoseregError, match="--icp-candidates must be >= 1, got 0"):
        make_method("ransac+icp", icp_candidates=0)
    assert make_method("ransac+icp", icp_candidates=5).candidates == 5
    with pytest.raises(PoseregError, match="--icp-keep must be >= 1, got 0"):
        make_method("ransac+icp", icp_keep=0)
    with pytest.raises(PoseregError, match="--icp-keep applies to ICP refinement: add --icp"):
        make_method("ransac", icp_keep=4)
    with pytest.raises(PoseregError, match="--icp-candidates applies to ICP refinement"):
        make_method("ransac", icp_candidates=4)
    assert make_method("ransac+icp", icp_keep=6).keep == 6
    assert make_method("ransac", icp="plane", icp_keep=2).keep == 2
    assert make_method("ransac+icp").keep == VerifyConfig().keep
    assert make_method("ransac+icp").candidates == 24  # the base default (PPF: its first 24 pose clusters)
    assert make_method("icp+icp", hypotheses=24).candidates == 24


def _ppf_available() -> bool:
    try:
        import cv2

        return hasattr(cv2, "ppf_match_3d")
    except ImportError:
        return False


@pytest.mark.skipif(_ppf_available(), reason="opencv-contrib is installed: PPF is available")
def test_ppf_without_opencv_contrib_says_how_to_install():
    with pytest.raises(
        PoseregError, match=r"ppf needs opencv-contrib-python-headless: pip install 'posereg\[ppf\]'"
    ):
        make_method("ppf")


@pytest.mark.skipif(not _ppf_available(), reason="needs opencv-contrib-python-headless (posereg[ppf])")
def test_ppf_then_icp_recovers_pose(drill):
    R = euler_zyx(2.0, 1.0, -2.5)
    Y = view(drill, R)
    coarse = make_method("ppf").register(drill, Y)
    assert_rigid(coarse)
    fine = make_method("ppf+icp").register(drill, Y)
    rot, trans = errors(fine, R)
    assert rot < 2.0 and trans < 5.0, (rot, trans)
