"""Planning anchors: K-means recovers known clusters; files round-trip; bad files fail in one line."""

import numpy as np
import pytest

from uncad.errors import DataError
from uncad.model.anchors import default_anchors, fit_anchors, kmeans, load_anchors, save_anchors
from uncad.scene import Command, command_from_future


def _line(speed, lateral, t=6):
    s = np.arange(1, t + 1) * 0.5
    return np.stack([speed * s, lateral * (s / s[-1]) ** 2], -1)


def test_kmeans_recovers_three_separated_clusters():
    rng = np.random.default_rng(0)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    pts = np.concatenate([c + 0.3 * rng.standard_normal((40, 2)) for c in centres])
    got, labels = kmeans(pts, 3, seed=1)
    # every true centre has a fitted centre within 0.2 m, and each cluster is labelled uniformly
    d = np.linalg.norm(got[:, None] - centres[None], axis=-1)
    assert d.min(0).max() < 0.2
    for i in range(3):
        assert len(set(labels[i * 40 : (i + 1) * 40])) == 1


def test_fit_anchors_recovers_per_command_manoeuvres():
    rng = np.random.default_rng(0)
    truth = {
        Command.STRAIGHT: [_line(3, 0), _line(10, 0)],
        Command.LEFT: [_line(5, 6), _line(8, 12)],
        Command.RIGHT: [_line(5, -6), _line(8, -12)],
    }
    fut, cmd = [], []
    for c, trajs in truth.items():
        for tr in trajs:
            fut.append(tr + 0.05 * rng.standard_normal((30, 6, 2)))
            cmd += [int(c)] * 30
    fut = np.concatenate(fut).astype(np.float32)
    anchors = fit_anchors(fut, np.array(cmd), modes=2, seed=0)
    assert anchors.shape == (3, 2, 6, 2) and anchors.dtype == np.float32
    for c, trajs in truth.items():
        for tr in trajs:
            err = np.abs(anchors[int(c)] - tr[None]).max(axis=(1, 2)).min()
            assert err < 0.1, (c, err)


def test_fit_anchors_ignores_incomplete_futures_and_fills_sparse_commands():
    fut = np.stack([_line(6, 0)] * 5 + [_line(60, 0)]).astype(np.float32)
    mask = np.ones((6, 6), bool)
    mask[-1, 3:] = False  # the outlier's future is incomplete: it must not pull a centre
    anchors = fit_anchors(fut, np.full(6, int(Command.STRAIGHT)), modes=1, mask=mask)
    np.testing.assert_allclose(anchors[Command.STRAIGHT, 0], _line(6, 0), atol=1e-5)
    # LEFT/RIGHT had no data: they keep the default arcs, which the command rule classifies correctly
    np.testing.assert_allclose(anchors[Command.LEFT], default_anchors(1)[Command.LEFT])


def test_default_anchors_follow_the_command_rule():
    a = default_anchors(6)
    for c in Command:
        for traj in a[int(c)]:
            if np.linalg.norm(traj[-1]) > 10:  # slow arcs barely move sideways; fast ones must turn
                assert command_from_future(traj, np.ones(6, bool)) == c
    assert np.all(np.diff(a[Command.STRAIGHT, :, -1, 0]) > 0)


def test_anchor_file_round_trip_and_errors(tmp_path):
    a = default_anchors(6)
    save_anchors(tmp_path / "a.npz", a)
    np.testing.assert_array_equal(load_anchors(tmp_path / "a.npz"), a)
    np.savez(tmp_path / "bad.npz", anchors=np.zeros((2, 6, 6, 2), np.float32))
    with pytest.raises(DataError, match="bad.npz: anchors: expected"):
        load_anchors(tmp_path / "bad.npz")
    with pytest.raises(DataError, match="missing.npz"):
        load_anchors(tmp_path / "missing.npz")
