import numpy as np
import pytest

from mpipjax import synthetic
from mpipjax.data import Channel, Demonstrations, Schema

SCHEMA = Schema(
  (Channel("a", "observed", "N"), Channel("b", "latent", "N"), Channel("u", "control", "rad"))
)


def _demos(n=3, t=20):
  rng = np.random.default_rng(0)
  return Demonstrations(SCHEMA, tuple(rng.normal(size=(t + i, 3)) for i in range(n)), 100.0)


def test_npz_round_trip(tmp_path):
  d = _demos()
  d.save_npz(tmp_path / "d.npz")
  back = Demonstrations.load_npz(tmp_path / "d.npz")
  assert back.schema == d.schema and back.sample_rate == 100.0
  assert len(back) == 3
  for a, b in zip(d.trajectories, back.trajectories):
    np.testing.assert_array_equal(a, b)


def test_npz_never_unpickles(tmp_path):
  p = tmp_path / "evil.npz"
  np.savez(
    p, header=np.array([{"x": 1}], dtype=object), samples=np.zeros((2, 3)), lengths=np.array([1, 1])
  )
  with pytest.raises(ValueError, match="pickle"):
    Demonstrations.load_npz(p)


def test_npz_wrong_version(tmp_path):
  d = _demos()
  d.save_npz(tmp_path / "d.npz")
  with np.load(tmp_path / "d.npz") as f:
    arrays = dict(f)
  import json

  header = json.loads(arrays["header"].tobytes())
  header["version"] = 99
  arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
  np.savez(tmp_path / "v.npz", **arrays)
  with pytest.raises(ValueError, match="version 99"):
    Demonstrations.load_npz(tmp_path / "v.npz")


def test_csv_round_trip(tmp_path):
  d = synthetic.cyclic_demos(3)
  d.save_csv(tmp_path / "csv")
  back = Demonstrations.load_csv(tmp_path / "csv")
  assert back.schema == d.schema
  assert back.schema.units == d.schema.units and back.schema.groups == d.schema.groups
  for a, b in zip(d.trajectories, back.trajectories):
    np.testing.assert_allclose(a, b, rtol=1e-15)


def test_select_and_index():
  d = _demos()
  s = d.select(["u", "b", "a"])
  assert s.schema.names == ("u", "b", "a")
  np.testing.assert_array_equal(s.trajectories[0][:, 0], d.trajectories[0][:, 2])
  with pytest.raises(ValueError, match="unknown channel 'zz'.*valid channels"):
    d.schema.index("zz")
  with pytest.raises(ValueError, match="group 'latent' has no channel"):
    d.select(["u", "a"])


@pytest.mark.parametrize(
  "trajs, match",
  [
    ([np.zeros((5, 3))], "at least 2 demonstrations"),
    ([np.zeros((5, 3)), np.zeros(5)], "rank 2"),
    ([np.zeros((5, 3)), np.zeros((5, 4))], "width D=3"),
    ([np.zeros((5, 3)), np.full((5, 3), np.nan)], "non-finite"),
    ([np.zeros((5, 3)), np.full((5, 3), np.inf)], "non-finite"),
    ([np.zeros((5, 3)), np.zeros((1, 3))], "at least 2 samples"),
  ],
)
def test_bad_demonstrations(trajs, match):
  with pytest.raises(ValueError, match=match):
    Demonstrations(SCHEMA, tuple(trajs), 100.0)


def test_bad_sample_rate():
  with pytest.raises(ValueError, match="sample_rate"):
    Demonstrations(SCHEMA, (np.zeros((5, 3)),) * 2, -1.0)


@pytest.mark.parametrize(
  "channels, match",
  [
    ((("a", "observed", "N"), ("a", "latent", "N"), ("u", "control", "")), "duplicate"),
    ((("a", "observed", "N"), ("b", "hidden", "N"), ("u", "control", "")), "group 'hidden'"),
    ((("a", "observed", "N"), ("u", "control", "")), "group 'latent' has no channel"),
    ((), "at least one channel"),
  ],
)
def test_bad_schema(channels, match):
  with pytest.raises(ValueError, match=match):
    Schema(tuple(Channel(*c) for c in channels))


def test_too_short_for_basis():
  with pytest.raises(ValueError, match="basis needs at least 30"):
    _demos(t=20).check_length(30)
