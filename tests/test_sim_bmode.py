"""B-mode simulator: bone echoes where an independent ray cast puts the mesh, shadows, contact, speckle."""

from __future__ import annotations

import numpy as np
import pytest

from spinemotion.geometry import from_rotvec, make_T, transform_points
from spinemotion.mock_hw.bmode import BModeSimulator, ProbeParams, probe_for_noise, probe_pose
from spinemotion.mock_hw.phantom import Phantom, PhantomParams, procedural_anatomy


@pytest.fixture(scope="module")
def phantom():
    return Phantom(procedural_anatomy(), seed=1)


@pytest.fixture(scope="module")
def sim(phantom):
    return BModeSimulator(phantom, seed=4)


def ray_hits(phantom, poses, origins_P, direction_P):
    """All (depth, level, |cos|) where rays cross a posed mesh triangle (Moller-Trumbore), sorted."""
    hits = [[] for _ in origins_P]
    for k, level in enumerate(phantom.levels, start=1):
        tri = transform_points(poses[level], phantom.anatomy.meshes[level].vertices)[
            phantom.anatomy.meshes[level].faces
        ]
        e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        p = np.cross(direction_P, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-15
        normals = np.cross(e1, e2)
        cos = np.abs(normals @ direction_P) / np.maximum(np.linalg.norm(normals, axis=1), 1e-30)
        for i, origin in enumerate(origins_P):
            s = origin - tri[:, 0]
            u = np.einsum("ij,ij->i", s, p) / np.where(ok, det, 1.0)
            q = np.cross(s, e1)
            v = (q @ direction_P) / np.where(ok, det, 1.0)
            t = np.einsum("ij,ij->i", e2, q) / np.where(ok, det, 1.0)
            good = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
            hits[i] += [(float(d), k, float(c)) for d, c in zip(t[good], cos[good], strict=True)]
    return [sorted(h) for h in hits]


def _poses_to_check(phantom):
    z = {lv: phantom.body_centres_P[lv][2] for lv in phantom.levels}
    flexed = phantom.pose_at("flexion", 1.0)
    return [
        (probe_pose(phantom, z["L2"] - 0.012), phantom.neutral()),
        (probe_pose(phantom, z["L3"] - 0.017, y_P=0.004), phantom.pose_at("left_lateral", 1.0)),
        (probe_pose(phantom, z["L4"], orientation="longitudinal", y_P=0.011), phantom.neutral()),
        (probe_pose(phantom, z["L1"] - 0.010, tilt_rad=0.15, press_m=0.002), flexed),
        (probe_pose(phantom, z["L3"], y_P=-0.006) @ from_rotvec([0, 0, 0.12], [0.01, 0, 0]), flexed),
    ]


def test_bone_line_lies_where_a_ray_cast_to_the_mesh_says(phantom, sim):
    dy = sim.probe.spacing_m[1]
    checked = slivers = 0
    for T_P_U, poses in _poses_to_check(phantom):
        frame = sim.render_frame(T_P_U, poses)
        columns = np.arange(4, sim.probe.columns - 4, 6)
        origins = transform_points(T_P_U, np.stack([columns * sim.dx, 0 * columns, 0 * columns], axis=1))
        for c, hits in zip(columns, ray_hits(phantom, poses, origins, T_P_U[:3, 1]), strict=True):
            in_view = [h for h in hits if h[0] < sim.probe.depth_m - 1e-3]
            if not [h for h in hits if h[0] < sim.probe.depth_m]:
                assert np.isnan(frame.bone_depth_m[c]) and not frame.label[:, c].any()
                continue
            if not in_view:
                continue  # bone in the last millimetre of the image
            depth, level, _ = in_view[0]
            missed = not abs(frame.bone_depth_m[c] - depth) < 0.5 * dy
            if missed and len(in_view) > 1 and in_view[1][0] - depth < 2.5e-3:
                slivers += 1  # a grazing chord through a sheet thinner than the 0.5 mm distance grid
                continue
            assert abs(frame.bone_depth_m[c] - depth) < 0.5 * dy, (c, frame.bone_depth_m[c], depth)
            assert frame.bone_level[c] == level
            if frame.incidence_cos[c] > 0.7:  # a surface the beam meets nearly head-on
                labelled = np.flatnonzero(frame.label[:, c])
                assert abs(labelled[0] - depth / dy) <= 1.0 and set(frame.label[labelled, c]) == {level}
                r = round(depth / dy)
                peak = r - 3 + int(np.argmax(frame.image[r - 3 : r + 8, c]))
                assert abs(peak - depth / dy) <= 2.0, (c, peak, depth / dy)
                tissue = np.median(frame.image[max(r - 40, 2) : r - 6, c])
                assert frame.image[peak, c] > tissue + 40
                checked += 1
    assert checked > 40 and slivers <= 0.05 * checked


def test_no_bone_echo_below_a_shadowing_surface(phantom, sim):
    dy = sim.probe.spacing_m[1]
    shadowed = 0
    for T_P_U, poses in _poses_to_check(phantom):
        frame = sim.render_frame(T_P_U, poses)
        columns = np.arange(2, sim.probe.columns - 2, 5)
        origins = transform_points(T_P_U, np.stack([columns * sim.dx, 0 * columns, 0 * columns], axis=1))
        for c, hits in zip(columns, ray_hits(phantom, poses, origins, T_P_U[:3, 1]), strict=True):
            deeper = [d for d, _, _ in hits[1:] if hits[0][0] + 0.004 < d < sim.probe.depth_m - 0.002]
            if (
                not deeper
                or frame.incidence_cos[c] < 0.5
                or abs(frame.bone_depth_m[c] - hits[0][0]) > 0.5 * dy
            ):
                continue  # (a first chord too thin to be resolved is tested above, not here)
            r = round(deeper[0] / dy)
            assert not frame.label[r - 3 :, c].any()
            assert frame.image[r - 3 : r + 4, c].max() < 0.6 * frame.image[:, c].max()
            shadowed += 1
        # and the shadow is dark overall compared with the tissue above the bone
        hit = np.isfinite(frame.bone_depth_m) & (frame.incidence_cos > 0.5)
        rows = np.arange(sim.probe.rows)[:, None]
        top = frame.bone_depth_m[None, :] / dy
        above = (rows < top - 6) & (rows > 10) & hit[None, :]
        below = (rows > top + 12) & (rows < top + 40) & hit[None, :]
        if above.sum() > 500 and below.sum() > 500:
            assert frame.image[below].mean() < 0.6 * frame.image[above].mean()
    assert shadowed > 10


def test_no_image_without_contact(phantom, sim):
    T = probe_pose(phantom, phantom.body_centres_P["L3"][2])
    lifted = make_T(t=[-(phantom.params.water_depth_m + 0.02), 0, 0]) @ T  # up out of the water, in air
    frame = sim.render_frame(lifted, phantom.neutral())
    assert not frame.coupled.any() and not frame.label.any()
    assert frame.image[40:].mean() < 5
    in_water = make_T(t=[-0.5 * phantom.params.water_depth_m, 0, 0]) @ T  # water couples the probe
    frame = sim.render_frame(in_water, phantom.neutral())
    assert frame.coupled.all()
    water_rows = int(0.4 * phantom.params.water_depth_m / sim.dy)
    assert frame.image[2:water_rows].mean() < 25  # water barely echoes
    assert frame.label.any()
    dry = Phantom(phantom.anatomy, PhantomParams(water_depth_m=0.0), seed=1)  # a gelatin block in air
    dry_sim = BModeSimulator(dry, seed=4)
    on_top = probe_pose(dry, dry.body_centres_P["L3"][2])
    assert dry_sim.render_frame(on_top, dry.neutral()).coupled.all()
    assert not dry_sim.render_frame(make_T(t=[-0.5e-3, 0, 0]) @ on_top, dry.neutral()).coupled.any()


def test_speckle_is_anchored_in_the_tissue(phantom, sim):
    poses = phantom.neutral()
    beside = float(phantom.bone_max_P[1] + 0.02)  # gelatin only, beside the spine
    T = probe_pose(phantom, phantom.body_centres_P["L2"][2], y_P=beside)
    a = sim.render(T, poses)[0].astype(float)
    shift = 6  # move the probe by whole columns: the same tissue shows up shifted in the image
    b = sim.render(make_T(t=T[:3, 0] * shift * sim.dx) @ T, poses)[0].astype(float)
    away = sim.render(make_T(t=T[:3, 2] * 3e-3) @ T, poses)[0].astype(float)  # 3 mm out of plane
    rows = slice(20, 120)

    def corr(x, y):
        x, y = x - x.mean(), y - y.mean()
        return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))

    assert corr(a[rows, shift + 20 : -20], b[rows, 20 : -20 - shift]) > 0.8
    assert corr(a[rows, 20:-20], away[rows, 20:-20]) < 0.3
    # the speckle is fully developed: envelope statistics of Rayleigh type in the linear domain
    envelope = 10 ** (
        (a[rows, 20:-20] / 255.0 * sim.probe.dynamic_range_db - sim.probe.dynamic_range_db) / 20
    )
    snr = envelope.mean() / envelope.std()
    assert 1.4 < snr < 2.6  # Rayleigh: 1.91 (depth gain varies a little over the patch)


def test_tissue_follows_a_moving_vertebra(phantom):
    top = phantom.levels[0]
    bent = phantom.pose_at("left_lateral", 0.3)
    motion = phantom.motions(bent)[top]
    near_rest = phantom.bone_surface_points(phantom.neutral(), top, posterior_only=True)[top][:50] - [
        0.004,
        0,
        0,
    ]
    near_now = transform_points(motion, near_rest)
    back = phantom.tissue_rest_points(near_now, bent)
    moved = np.linalg.norm(near_now - near_rest, axis=1)
    assert np.median(np.linalg.norm(back - near_rest, axis=1)) < 0.35 * np.median(moved)


def test_noise_levels_set_the_artefact_rate():
    assert probe_for_noise("none").spurious_echo_frame_fraction == 0.0
    assert probe_for_noise("realistic", ProbeParams(rows=128)).spurious_echo_frame_fraction == 0.03
    assert probe_for_noise("realistic", ProbeParams(rows=128)).rows == 128


def test_spurious_echoes_are_injected_but_not_labelled(phantom):
    clean = BModeSimulator(phantom, seed=2)
    noisy = BModeSimulator(phantom, ProbeParams(spurious_echo_frame_fraction=1.0), seed=2)
    T = probe_pose(phantom, phantom.body_centres_P["L3"][2] - 0.015)
    a, b = clean.render_frame(T, phantom.neutral()), noisy.render_frame(T, phantom.neutral())
    assert not a.spurious_boxes and b.spurious_boxes
    assert np.array_equal(a.label, b.label)
    r0, c0, r1, c1 = b.spurious_boxes[0]
    assert b.image[r0 : r1 + 1, c0 : c1 + 1].max() > a.image[r0 : r1 + 1, c0 : c1 + 1].max() + 40


def test_frames_are_seeded_and_sized(phantom):
    probe = ProbeParams(columns=192, rows=320, depth_m=0.08)
    T = probe_pose(phantom, phantom.body_centres_P["L2"][2])
    one = BModeSimulator(phantom, probe, seed=9).render(T, phantom.neutral())
    two = BModeSimulator(phantom, probe, seed=9).render(T, phantom.neutral())
    assert one[0].shape == (320, 192) and one[0].dtype == np.uint8 and one[1].dtype == np.uint8
    assert np.array_equal(one[0], two[0]) and np.array_equal(one[1], two[1])
    R_frame = BModeSimulator(phantom, probe, seed=9).render_R(phantom.T_R_P @ T, phantom.neutral())
    assert np.array_equal(R_frame[1], one[1])


def test_bad_poses_are_refused_with_a_clear_error(phantom, sim):
    T = probe_pose(phantom, phantom.body_centres_P["L2"][2])
    poses = dict(phantom.neutral())
    del poses["L3"]
    with pytest.raises(ValueError, match="L3"):
        sim.render(T, poses)
    with pytest.raises(ValueError, match="rigid"):
        sim.render(T * 2.0, phantom.neutral())
