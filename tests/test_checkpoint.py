"""Orbax checkpoints: round trips, and clear errors for missing / partial / mismatched ones."""

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpipjax import checkpoint, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.primitives import FitConfig, fit


def _model(kind="vonmises"):
  return fit(
    synthetic.cyclic_demos(8, seed=3, mean_length=60), FitConfig(basis=BasisConfig(kind, 6))
  )


@pytest.mark.parametrize("kind", ["vonmises", "gaussian"])
def test_model_round_trip_restores_identical_arrays(tmp_path, kind, x64):
  model = _model(kind)
  cfg = FitConfig(basis=BasisConfig(kind, 6))
  checkpoint.save_model(tmp_path / "ck", model, config=cfg, metadata={"demos": "x.npz"})
  out = checkpoint.load_model(tmp_path / "ck")
  assert out.step == 0
  assert out.model.layout == model.layout
  assert out.model.basis.kind == kind
  a, b = checkpoint.model_arrays(model), checkpoint.model_arrays(out.model)
  assert a.keys() == b.keys()
  for k in a:
    assert a[k].dtype == b[k].dtype == np.float64, k
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  assert out.config["basis"] == {"kind": kind, "n_basis": 6, "width": None}
  assert out.metadata["demos"] == "x.npz" and "jax" in out.metadata
  # The restored model works like the original.
  phase = jnp.linspace(0, 1, 5)
  np.testing.assert_array_equal(
    out.model.trajectory(out.model.weight_mean, phase), model.trajectory(model.weight_mean, phase)
  )


def test_existing_step_needs_overwrite_and_latest_is_loaded(tmp_path):
  model = _model()
  checkpoint.save_model(tmp_path, model)
  with pytest.raises(ValueError, match="already has step 0"):
    checkpoint.save_model(tmp_path, model)
  other = model._replace(weight_mean=model.weight_mean + 1.0)
  checkpoint.save_model(tmp_path, other, step=3)
  out = checkpoint.load_model(tmp_path)
  assert out.step == 3
  np.testing.assert_array_equal(out.model.weight_mean, other.weight_mean)
  assert checkpoint.load_model(tmp_path, step=0).step == 0
  with pytest.raises(ValueError, match=r"no step 7; available steps: \[0, 3\]"):
    checkpoint.load_model(tmp_path, step=7)


def test_missing_and_partial_checkpoints_error_clearly(tmp_path):
  with pytest.raises(ValueError, match="no such directory"):
    checkpoint.load_model(tmp_path / "nowhere")
  os.makedirs(tmp_path / "empty")
  with pytest.raises(ValueError, match="no finished checkpoint"):
    checkpoint.load_model(tmp_path / "empty")
  model = _model()
  checkpoint.save_model(tmp_path / "a", model)
  shutil.rmtree(tmp_path / "a" / "0" / "model")
  with pytest.raises(ValueError, match="missing item 'model'"):
    checkpoint.load_model(tmp_path / "a")
  checkpoint.save_model(tmp_path / "b", model)
  shutil.rmtree(tmp_path / "b" / "0" / "meta")
  with pytest.raises(ValueError, match="missing item 'meta'"):
    checkpoint.load_model(tmp_path / "b")
  # Array data removed but the item directory left: orbax fails, we name the item.
  checkpoint.save_model(tmp_path / "c", model)
  for root, _, files in os.walk(tmp_path / "c" / "0" / "model"):
    for f in files:
      if "ocdbt" in root or f == "manifest.ocdbt":
        os.remove(os.path.join(root, f))
  with pytest.raises(ValueError, match="cannot read item 'model'"):
    checkpoint.load_model(tmp_path / "c")


def _edit_meta(directory, edit):
  path = os.path.join(directory, "0", "meta", "metadata")
  with open(path) as f:
    meta = json.load(f)
  edit(meta)
  with open(path, "w") as f:
    json.dump(meta, f)


def test_mismatched_checkpoints_error_clearly(tmp_path):
  model = _model()
  checkpoint.save_model(tmp_path, model)
  with pytest.raises(ValueError, match="differ from the expected"):
    checkpoint.load_model(tmp_path, expected_channels=["heel_force"])
  assert checkpoint.load_model(tmp_path, expected_channels=model.layout.names).step == 0
  _edit_meta(tmp_path, lambda m: m.update(schema_version=99))
  with pytest.raises(ValueError, match="schema version 99, this mpipjax reads version 1"):
    checkpoint.load_model(tmp_path)
  _edit_meta(tmp_path, lambda m: m.update(schema_version=1, format="something.else"))
  with pytest.raises(ValueError, match="format 'something.else'"):
    checkpoint.load_model(tmp_path)

  def drop_channel(m):
    m["format"] = checkpoint.MODEL_FORMAT
    for k in ("names", "groups", "units"):
      m["layout"][k] = m["layout"][k][:-1]

  _edit_meta(tmp_path, drop_channel)
  with pytest.raises(ValueError, match="needs"):
    checkpoint.load_model(tmp_path)


def test_a_sweep_state_is_not_a_model(tmp_path):
  checkpoint.save_state(tmp_path, 0, {"x": np.zeros(3)})
  with pytest.raises(ValueError, match="format 'mpipjax.state', expected 'mpipjax.ipmodel'"):
    checkpoint.load_model(tmp_path)


def test_sweep_state_resumes(tmp_path):
  like = {"mean": jnp.zeros(4), "count": jnp.asarray(0), "best": (np.ones(2), np.float64(2.0))}
  assert checkpoint.restore_state(tmp_path / "run", like) is None  # fresh run
  assert checkpoint.latest_step(tmp_path / "run") is None
  for step in range(4):
    state = jax.tree_util.tree_map(lambda x: x + step, like)
    checkpoint.save_state(tmp_path / "run", step, state, {"stage": "amputee", "gen": step})
  assert checkpoint.latest_step(tmp_path / "run") == 3
  out = checkpoint.restore_state(tmp_path / "run", like)
  assert out.step == 3 and out.metadata["gen"] == 3 and out.metadata["stage"] == "amputee"
  np.testing.assert_array_equal(out.state["mean"], np.full(4, 3.0))
  assert int(out.state["count"]) == 3
  # max_to_keep=2 keeps the two newest steps.
  with pytest.raises(ValueError, match=r"available steps: \[2, 3\]"):
    checkpoint.restore_state(tmp_path / "run", like, step=0)
  with pytest.raises(ValueError, match="does not match `like`"):
    checkpoint.restore_state(tmp_path / "run", {"mean": jnp.zeros(5)})
