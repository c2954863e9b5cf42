import math

import pytest
import torch

from effloc.pose import (decode_output, denormalize_translation, hemisphere, load_pose_stats,
                         normalize_translation, qexp, qlog, qmul, rotation_error_deg, translation_error_m,
                         turned_to_look_through)


def random_unit_quaternions(n: int, seed: int = 0) -> torch.Tensor:
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return hemisphere(q / q.norm(dim=-1, keepdim=True))


def test_qexp_of_qlog_round_trips():
    q = random_unit_quaternions(1000)
    assert torch.allclose(qexp(qlog(q)), q, atol=1e-12)


def test_qlog_of_qexp_round_trips_inside_the_principal_ball():
    l = torch.randn(1000, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    l = l / l.norm(dim=-1, keepdim=True) * torch.rand(1000, 1, dtype=torch.float64) * (math.pi / 2 - 1e-6)
    assert torch.allclose(qlog(qexp(l)), l, atol=1e-10)


def test_known_values():
    # 90 degrees about z: q = [cos 45, 0, 0, sin 45], log q = [0, 0, pi/4]
    q = torch.tensor([[math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]], dtype=torch.float64)
    assert torch.allclose(qlog(q), torch.tensor([[0.0, 0.0, math.pi / 4]], dtype=torch.float64))
    assert torch.allclose(qexp(torch.tensor([[0.0, 0.0, math.pi / 4]], dtype=torch.float64)), q)
    # identity <-> zero, with no NaN from 0/0
    ident = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
    assert torch.equal(qlog(ident), torch.zeros(1, 3))
    assert torch.equal(qexp(torch.zeros(1, 3)), ident)


def test_qexp_is_unit_length():
    l = torch.randn(500, 3, generator=torch.Generator().manual_seed(2)) * 3
    assert torch.allclose(qexp(l).norm(dim=-1), torch.ones(500), atol=1e-6)


def test_hemisphere_keeps_w_non_negative_and_the_rotation():
    q = torch.randn(100, 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    h = hemisphere(q)
    assert (h[:, 0] >= 0).all()
    assert torch.allclose(h.abs(), q.abs())
    assert torch.allclose(rotation_error_deg(h, q), torch.zeros(100, dtype=torch.float64), atol=1e-5)


def test_rotation_error_known_angles():
    ident = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    for degrees in (0.5, 10.0, 90.0, 179.0):
        half = math.radians(degrees) / 2
        q = torch.tensor([[math.cos(half), math.sin(half), 0.0, 0.0]], dtype=torch.float64)
        assert rotation_error_deg(q, ident).item() == pytest.approx(degrees, abs=1e-6)
        assert rotation_error_deg(-q, ident).item() == pytest.approx(degrees, abs=1e-6)


def test_translation_normalization_round_trips_and_errors():
    mean, std = torch.tensor([10.0, -2.0, 0.5]), torch.tensor([4.0, 2.0, 0.25])
    t = torch.randn(50, 3) * 5
    assert torch.allclose(denormalize_translation(normalize_translation(t, mean, std), mean, std), t, atol=1e-5)
    assert translation_error_m(torch.tensor([[3.0, 4.0, 0.0]]), torch.zeros(1, 3)).item() == pytest.approx(5.0)


def test_decode_output_layout():
    out = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, math.pi / 4]])
    position, orientation = decode_output(out, torch.tensor([1.0, 1.0, 1.0]), torch.tensor([2.0, 2.0, 2.0]))
    assert torch.allclose(position, torch.tensor([[3.0, 5.0, 7.0]]))
    assert torch.allclose(orientation, torch.tensor([[math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]]))


def test_load_pose_stats(tmp_path):
    good = tmp_path / "pose_stats.txt"
    good.write_text("1 2 3\n0.5 0.25 1\n")
    assert load_pose_stats(str(good)) == ([1.0, 2.0, 3.0], [0.5, 0.25, 1.0])
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n0 1 1\n")
    with pytest.raises(ValueError, match="positive"):
        load_pose_stats(str(bad))


def rotation_matrix(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
    ])


def test_qmul_composes_rotations_like_their_matrices():
    a, b = random_unit_quaternions(2, seed=4)
    assert torch.allclose(rotation_matrix(qmul(a, b)), rotation_matrix(a) @ rotation_matrix(b), atol=1e-12)


@pytest.mark.parametrize("x, y", [(0.15, 0.0), (0.0, -0.1), (0.1, 0.2), (-0.3, 0.05)])
def test_the_turned_camera_looks_through_the_image_point_and_keeps_its_horizon(x, y):
    q = random_unit_quaternions(1, seed=7)[0]
    turned = rotation_matrix(qexp(turned_to_look_through(qlog(q), x, y)))
    r = rotation_matrix(q)
    ray = r @ torch.tensor([x, y, 1.0], dtype=torch.float64)
    assert torch.allclose(turned[:, 2], ray / ray.norm(), atol=1e-12)  # the optical axis through (x, y)
    # A yaw, then a pitch: the turned x axis stays in the plane of the camera's own x and z axes.
    assert abs(float(turned[:, 0] @ r[:, 1])) < 1e-12
    assert torch.allclose(turned_to_look_through(qlog(q), 0.0, 0.0), qlog(q), atol=1e-12)
