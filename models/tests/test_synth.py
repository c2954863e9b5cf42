"""The synthetic scene: deterministic, readable in every layout, distinct walks over one space."""

import json

import numpy as np
import pytest

from effloc.data import read_dataset
from effloc.data.layouts import WRITABLE
from effloc.synth import ROOM, WALK_HIGH, WALK_LOW, Camera, Room, Structure, _split_frames, render_dataset

SMALL = dict(train_frames=6, test_frames=3, train_walks=2, test_walks=1, camera=Camera(160, 120, 131.25, 131.25),
             workers=2, progress=False)


@pytest.mark.parametrize("fmt", sorted(WRITABLE))
def test_every_layout_is_written_and_read_back_with_the_walks_poses(tmp_path, fmt):
    info = render_dataset(tmp_path, fmt, seed=3, **SMALL)
    assert info["train_frames"] == 6 and info["test_frames"] == 3
    scene = read_dataset(fmt, tmp_path)
    expected = _split_frames(fmt, 6, 2, 1, 3) + _split_frames(fmt, 3, 1, 3, 3)
    got = scene.train + scene.test
    assert [f.name for f in got] == [f.name for f in expected]
    for g, e in zip(got, expected):
        assert np.abs(g.position - e.position).max() <= 1e-6
        assert np.abs(g.rotation - e.rotation).max() <= 1e-6
    assert len(scene.sequences("train")) == 2 and len(scene.sequences("test")) == 1
    assert json.loads((tmp_path / "synth.json").read_text())["format"] == fmt


def test_rendering_is_deterministic_for_a_seed(tmp_path):
    render_dataset(tmp_path / "a", "cambridge", seed=5, **SMALL)
    render_dataset(tmp_path / "b", "cambridge", seed=5, **SMALL)
    render_dataset(tmp_path / "c", "cambridge", seed=6, **SMALL)
    name = "seq1/frame00001.png"
    assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert (tmp_path / "a" / name).read_bytes() != (tmp_path / "c" / name).read_bytes()


def test_validation_walks_leave_train_and_test_as_they_were(tmp_path):
    render_dataset(tmp_path / "plain", "7scenes", seed=5, **SMALL)
    info = render_dataset(tmp_path / "val", "7scenes", seed=5, val_frames=4, val_walks=1, **SMALL)
    assert info["val_frames"] == 4
    plain, with_val = read_dataset("7scenes", tmp_path / "plain"), read_dataset("7scenes", tmp_path / "val")
    assert plain.val == [] and [f.sequence for f in with_val.val] == ["seq-04"] * 4
    for a, b in zip(plain.train + plain.test, with_val.train + with_val.test):
        assert a.name == b.name and a.image.read_bytes() == b.image.read_bytes()
    # Any layout can hold training sequences out instead.
    held = read_dataset("7scenes", tmp_path / "plain", val_sequences=["seq-02"])
    assert {f.sequence for f in held.val} == {"seq-02"} and {f.sequence for f in held.train} == {"seq-01"}
    with pytest.raises(Exception, match="seq-09 not in the training split"):
        read_dataset("7scenes", tmp_path / "plain", val_sequences=["seq-09"])
    with pytest.raises(ValueError, match="7scenes layout only"):
        render_dataset(tmp_path / "c", "cambridge", seed=5, val_frames=2, **SMALL)


def test_a_scene_without_a_validation_split_holds_out_the_tail_of_every_training_walk(tmp_path):
    render_dataset(tmp_path / "plain", "7scenes", seed=5, **SMALL)
    whole = read_dataset("7scenes", tmp_path / "plain")
    held = read_dataset("7scenes", tmp_path / "plain", val_fraction=0.25)
    for sequence in whole.sequences("train"):
        frames = [f.name for f in whole.train if f.sequence == sequence]
        n = round(len(frames) * 0.25)
        assert [f.name for f in held.val if f.sequence == sequence] == frames[-n:]
        assert [f.name for f in held.train if f.sequence == sequence] == frames[:-n]
    assert [f.name for f in held.test] == [f.name for f in whole.test]  # the test split untouched
    assert any("last 25%" in note for note in held.notes)
    # A layout's own validation split (or --val-sequences) is kept as it is.
    info = render_dataset(tmp_path / "val", "7scenes", seed=5, val_frames=4, val_walks=1, **SMALL)
    assert len(read_dataset("7scenes", tmp_path / "val", val_fraction=0.25).val) == info["val_frames"]
    with pytest.raises(Exception, match="between 0 and 1"):
        read_dataset("7scenes", tmp_path / "plain", val_fraction=1.5)


def test_with_three_training_walks_and_no_validation_split_the_last_walk_is_held_out_whole(tmp_path):
    from effloc.index import calibration_is_optimistic

    render_dataset(tmp_path / "three", "7scenes", seed=6, **{**SMALL, "train_frames": 9, "train_walks": 3})
    whole = read_dataset("7scenes", tmp_path / "three")
    walks = whole.sequences("train")
    assert len(walks) == 3
    held = read_dataset("7scenes", tmp_path / "three", val_fraction=0.1)
    assert held.sequences("val") == [walks[-1]] and held.sequences("train") == walks[:-1]
    assert [f.name for f in held.val] == [f.name for f in whole.train if f.sequence == walks[-1]]
    assert any(f"walk {walks[-1]} held out whole" in note for note in held.notes)
    # A whole walk calibrates as the service is used; tails of training walks do not.
    assert not calibration_is_optimistic(held.train, held.val)
    # With two walks, the tails of both: flagged as optimistic.
    render_dataset(tmp_path / "two", "7scenes", seed=6, **SMALL)
    tailed = read_dataset("7scenes", tmp_path / "two", val_fraction=0.25)
    assert tailed.sequences("val") == tailed.sequences("train")
    assert calibration_is_optimistic(tailed.train, tailed.val)


def test_every_view_is_textured_and_different_poses_look_different():
    room = Room(0)
    camera = Camera(160, 120, 131.25, 131.25)
    frames = _split_frames("7scenes", 40, 1, 1, 0)
    images = [room.render(f.rotation, f.position, camera) for f in frames[::8]]
    for img in images:
        assert img.shape == (120, 160, 3) and img.dtype == np.uint8
        assert img.std() > 20  # not a flat wall: texture everywhere
    diffs = [np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(images, images[1:])]
    assert min(diffs) > 10


def test_another_structure_moves_the_furniture_and_changes_the_bare_surfaces_but_not_the_pictures():
    """Two seeds share a structure (a bare wall looks the same in both, but for its tint);
    --structure-seed builds another, with the furniture clear of every walk."""
    assert Structure.random(41) == Structure.random(41) and Structure.random(41) != Structure.random(43)
    for seed in range(20):
        for low, size in Structure.random(seed).furniture:
            low, high = np.asarray(low), np.asarray(low) + np.asarray(size)
            assert (low >= 0).all() and (high <= ROOM).all()
            # outside the walkable box in x or in y (every camera stands inside it)
            assert (high[:2] < WALK_LOW[:2]).any() or (low[:2] > WALK_HIGH[:2]).any()
    camera = Camera(160, 120, 131.25, 131.25)
    frames = _split_frames("7scenes", 40, 1, 1, 0)[::8]
    shared = [Room(0).render(f.rotation, f.position, camera) for f in frames]
    other = Room(0, Structure.random(41))
    moved = [other.render(f.rotation, f.position, camera) for f in frames]
    grey = lambda img: img.astype(float).mean(axis=2)  # noqa: E731
    # The same pictures hang in the same places, so some pixels agree; most do not.
    changed = [np.mean(np.abs(grey(a) - grey(b)) > 8) for a, b in zip(shared, moved)]
    assert all(0.3 < c < 0.995 for c in changed), changed
    assert Room(0, Structure()).room_surfaces[0].texture.tobytes() == Room(0).room_surfaces[0].texture.tobytes()


def test_train_and_test_walks_are_distinct_but_cover_the_same_space():
    train = _split_frames("7scenes", 600, 4, 1, 0)
    test = _split_frames("7scenes", 200, 2, 5, 0)
    p_train = np.stack([f.position for f in train])
    p_test = np.stack([f.position for f in test])
    for p in (p_train, p_test):
        assert (p >= WALK_LOW - 1e-9).all() and (p <= WALK_HIGH + 1e-9).all()
    distance = np.linalg.norm(p_test[:, None] - p_train[None], axis=2)
    assert distance.min() > 1e-3                       # not the same frames
    assert np.median(distance.min(axis=1)) < 0.5       # but the same space
    # every heading is seen in training: 8 bins of 45 degrees about the vertical
    yaw = np.degrees(np.arctan2([f.rotation[1, 2] for f in train], [f.rotation[0, 2] for f in train]))
    assert len(np.unique(((yaw + 180) // 45).astype(int))) == 8


def test_a_shifted_training_crop_is_labelled_with_the_camera_that_sees_it(tmp_path):
    """The crop-aware rotation label, against the renderer: the room seen from the label's
    rotation looks like the shifted crop (its centre, where a translation is exact), and
    the frame's own rotation, or one turned the other way, does not."""
    import torch
    from PIL import Image

    from effloc.data import Frame
    from effloc.data.cache import ImageCache, PoseDataset
    from effloc.data.geometry import matrix_from_quaternion
    from effloc.data.targets import PoseStats, targets
    from effloc.pose import qexp
    from effloc.train import crop_focal_lengths

    room, camera = Room(0), Camera()  # 640 x 480, f = 525: 341 x 256 once resized
    frame = _split_frames("7scenes", 40, 1, 1, 0)[5]

    def centre_patch(rotation, name):
        path = tmp_path / name
        Image.fromarray(room.render(rotation, frame.position, camera)).save(path)
        shot = Frame(path, name, "s", rotation, frame.position)
        x, _ = PoseDataset(ImageCache([shot], 256, tmp_path / "cache", False), torch.zeros(1, 6))[0]
        return x[:, 80:176, 80:176]

    own_patch = centre_patch(frame.rotation, "frame.png")  # also writes the frame the crop is taken from
    shot = Frame(tmp_path / "frame.png", "frame.png", "s", frame.rotation, frame.position)
    stats = PoseStats(np.zeros(3), np.ones(3))
    cache = ImageCache([shot], 256, tmp_path / "cache", False)
    dataset = PoseDataset(cache, targets([shot], stats), train=True, focal_px=crop_focal_lengths([shot], 256, 525.0))
    assert dataset.focal_px == [pytest.approx(280.0)]
    pixels = torch.from_numpy(np.array(cache[0])).permute(2, 0, 1).float() / 255.0
    torch.manual_seed(3)
    for _ in range(100):  # a crop well off the centre (42 px): the free crop begins at 0..85 px
        x, label = dataset[0]
        seen = x * 0.5 + 0.5
        left = next(l for l in range(86) if torch.allclose(seen[:, 128], pixels[:, 128, l:l + 256], atol=1e-6))
        if abs(left - 42) >= 25:
            break
    else:
        pytest.fail("no training crop 25 px off the centre")
    crop = x[:, 80:176, 80:176]
    turned = matrix_from_quaternion(qexp(label[3:].double()).numpy())
    own = frame.rotation
    other_way = own @ (own.T @ turned).T  # the same turn, the other way
    difference = {name: float((crop - centre_patch(r, f"{name}.png")).abs().mean())
                  for name, r in (("label", turned), ("other_way", other_way))}
    difference["own"] = float((crop - own_patch).abs().mean())
    assert difference["label"] < 0.5 * min(difference["own"], difference["other_way"]), difference


def _on_a_surface(points: np.ndarray, room: Room, tol: float = 2e-3) -> np.ndarray:
    """Which scene points lie on the room's walls, floor or ceiling, or on a box's face."""
    from effloc.synth import ROOM

    on = (np.abs(points) < tol).any(axis=1) | (np.abs(points - ROOM) < tol).any(axis=1)
    for box in room.boxes:
        inside = ((points >= box.low - tol) & (points <= box.high + tol)).all(axis=1)
        face = (np.abs(points - box.low) < tol).any(axis=1) | (np.abs(points - box.high) < tol).any(axis=1)
        on |= inside & face
    return on


def test_depth_is_written_registered_to_colour_and_lifts_pixels_onto_the_scene(tmp_path):
    """Every pixel's depth (16-bit millimetres), back-projected through the written
    intrinsics and the frame's pose, lands on a surface of the room (to the millimetre
    of rounding), and on the same point that another frame's depth sees."""
    from PIL import Image

    from effloc.synth import INTRINSICS_FILE, depth_path

    render_dataset(tmp_path, "7scenes", seed=3, **SMALL)
    scene = read_dataset("7scenes", tmp_path)
    width, height, fx, fy, cx, cy = (float(v) for v in (tmp_path / INTRINSICS_FILE).read_text().split("\n")[1].split())
    assert (width, height, fx, fy, cx, cy) == (160, 120, 131.25, 131.25, 79.5, 59.5)
    room = Room(3)
    frame = scene.train[0]
    depth_file = depth_path(frame.image)
    assert depth_file.name == frame.image.name.replace(".color.png", ".depth.png")
    depth = np.asarray(Image.open(depth_file)).astype(np.float64) / 1000.0
    assert depth.shape == (120, 160) and depth.min() > 0.1
    v, u = np.mgrid[0:120, 0:160]
    camera = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], axis=-1).reshape(-1, 3)
    world = camera @ frame.rotation.T + frame.position
    assert _on_a_surface(world, room).mean() > 0.98
    # The same point seen from the next frame: project, and compare with its own depth.
    other = scene.train[1]
    in_other = (world - other.position) @ other.rotation
    z = in_other[:, 2]
    pu = np.round(fx * in_other[:, 0] / z + cx).astype(int)
    pv = np.round(fy * in_other[:, 1] / z + cy).astype(int)
    seen = (z > 0) & (pu >= 0) & (pu < 160) & (pv >= 0) & (pv < 120)
    assert seen.mean() > 0.3
    other_depth = np.asarray(Image.open(depth_path(other.image))).astype(np.float64) / 1000.0
    agree = np.abs(other_depth[pv[seen], pu[seen]] - z[seen]) < 0.02 * z[seen]
    assert agree.mean() > 0.8  # the rest is hidden from there, or a pixel's rounding off an edge
