"""The device runtime trusts nothing: `step`'s strict input contract and `load`'s refusals
(every failure a ``ControllerFileError``; the contents validated after the checksums)."""

import functools
import json
import zipfile

import jax
import numpy as np
import pytest

from mpipjax import enkf, mpc, synthetic
from mpipjax.basis import BasisConfig
from mpipjax.costs import CostConfig
from mpipjax.export import freeze, runtime
from mpipjax.export.runtime import ControllerFileError, DeviceController
from mpipjax.primitives import FitConfig, fit


@functools.cache
def _frozen():
  with jax.enable_x64(True):
    model = fit(
      synthetic.cyclic_demos(8, seed=1, mean_length=50),
      FitConfig(basis=BasisConfig("vonmises", 5)),
    )
    cfg = mpc.MPCConfig(cost=CostConfig(), n_candidates=4, iterations=10)
    return freeze(
      model,
      enkf.FilterConfig(update="sqrt"),
      enkf.default_params(model, phase_process_noise=0.0),
      cfg,
      mpc.default_params(model, cfg, {"knee_force_reduction": 1.0, "control_change": 0.1}),
    )


def _ctl() -> DeviceController:
  return _frozen().controller()


# ---- step(): the input contract ----------------------------------------------------------------


def test_full_form_needs_a_mask_and_reads_only_the_observed_slots():
  ctl = _ctl()
  o = synthetic.stream(1, seed=2, length=50)[0][5]
  with pytest.raises(ValueError, match="mask: required with the full form"):
    ctl.step(o)
  # Zeros (or anything) in the latent and control slots, even marked valid, are not measurements.
  zeros = o.copy()
  zeros[4:] = 0.0
  a = ctl.step(zeros, np.ones(7, bool))
  est = ctl.predicted_channels()
  ctl.reset()
  b = ctl.step(o[:4])
  np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(est, ctl.predicted_channels())


@pytest.mark.parametrize(
  "obs, match",
  [
    (np.zeros((2, 2)), r"obs: expected a 1-D vector, got shape \(2, 2\)"),
    (np.zeros((1, 4)), r"obs: expected a 1-D vector, got shape \(1, 4\)"),
    (np.ones(4, bool), "obs: expected real numbers, got dtype bool"),
    (np.array(["1.0", "2", "3", "4"]), "obs: expected real numbers, got dtype <U3"),
    (np.array(["2026-01-01"] * 4, "datetime64[D]"), "obs: expected real numbers, got dtype dat"),
    (np.zeros(4, complex), "obs: expected real numbers, got dtype complex"),
    ([1.0, None, 2.0, 3.0], "obs: expected real numbers, got dtype object"),
    ([[1.0, 2.0], [3.0]], "obs: expected a 1-D vector of real numbers"),
    (5.0, r"obs: expected a 1-D vector, got shape \(\)"),
    (np.zeros(3), r"obs: expected 4 values \(channels \['heel_force'"),
  ],
)
def test_bad_obs_is_a_value_error_naming_obs(obs, match):
  ctl = _ctl()
  with pytest.raises(ValueError, match=match):
    ctl.step(obs)
  assert ctl.counters["steps"] == 0


@pytest.mark.parametrize(
  "mask, match",
  [
    (np.array(["False"] * 4), "mask: expected booleans, got dtype <U5"),
    (np.array([1, 0, 1, 1]), "mask: expected booleans, got dtype int64"),
    (np.zeros(4), "mask: expected booleans, got dtype float64"),
    (np.ones((2, 2), bool), r"mask: expected shape \(4,\), got \(2, 2\)"),
    (np.ones(3, bool), r"mask: expected shape \(4,\), got \(3,\)"),
    (True, r"mask: expected shape \(4,\), got \(\)"),
  ],
)
def test_bad_mask_is_a_value_error_naming_mask(mask, match):
  with pytest.raises(ValueError, match=match):
    _ctl().step(np.zeros(4), mask)


def test_a_list_of_bools_is_a_mask():
  ctl = _ctl()
  a = ctl.step(np.full(4, 100.0), [True, False, True, True])
  ctl.reset()
  np.testing.assert_array_equal(a, ctl.step(np.full(4, 100.0), np.array([1, 0, 1, 1], bool)))


@pytest.mark.parametrize("dt", [-1.0, 0.0, np.nan, np.inf, -np.inf, np.float32("nan")])
def test_invalid_dt_is_counted_missing_time(dt):
  ctl = _ctl()
  a = ctl.step(np.full(4, 100.0), None, dt)
  assert ctl.counters["dt_invalid"] == 1
  ctl.reset()
  np.testing.assert_array_equal(a, ctl.step(np.full(4, 100.0)))  # the nominal step
  assert ctl.counters["dt_invalid"] == 1


@pytest.mark.parametrize("dt", ["1.0", True, [1.0], np.ones(2), 1 + 0j])
def test_non_numeric_dt_is_a_value_error(dt):
  with pytest.raises(ValueError, match="dt_steps: expected a real number"):
    _ctl().step(np.zeros(4), None, dt)


def test_numeric_dt_forms_are_accepted():
  ctl = _ctl()
  for dt in (1, 2.0, np.float32(1.5), np.int64(1), np.array(1.0)):
    assert np.all(np.isfinite(ctl.step(np.full(4, 100.0), None, dt)))
  assert ctl.counters["dt_invalid"] == 0


# ---- load(): every failure a ControllerFileError ------------------------------------------


def _saved(tmp_path):
  path = tmp_path / "controller.npz"
  _frozen().save(path)
  return path


def _refused(path, match):
  with pytest.raises(ControllerFileError, match=match):
    DeviceController.load(path)


def test_byte_flips_anywhere_are_refused(tmp_path):
  path = _saved(tmp_path)
  raw = path.read_bytes()
  # Byte 68 lies in the first member's .npy header (a tokenizer error in NumPy's parser); the
  # rest: every 7th byte of the first 2 KiB and a stride over the whole file.
  positions = sorted({68, *range(0, 2048, 7), *range(0, len(raw), max(len(raw) // 300, 1))})
  for at in positions:
    for bit in (0x01, 0x80):
      flipped = bytearray(raw)
      flipped[at] ^= bit
      p = tmp_path / "flipped.npz"
      p.write_bytes(bytes(flipped))
      try:
        DeviceController.load(p)
      except ControllerFileError:
        continue
      # a flip that changes nothing the file is read by (e.g. a zip comment field) may load
      ok = DeviceController.load(p)
      np.testing.assert_array_equal(ok.initial_ensemble, _ctl().initial_ensemble)


def test_truncations_and_foreign_files_are_refused(tmp_path):
  path = _saved(tmp_path)
  raw = path.read_bytes()
  for n in (0, 1, 4, 30, 100, len(raw) // 2, len(raw) - 22, len(raw) - 1):
    (tmp_path / "cut.npz").write_bytes(raw[:n])
    _refused(tmp_path / "cut.npz", "unreadable or corrupt")
  np.save(tmp_path / "array.npy", np.zeros(3))
  _refused(tmp_path / "array.npy", "unreadable or corrupt")
  _refused(tmp_path / "missing.npz", "unreadable or corrupt")
  _refused(tmp_path, "unreadable or corrupt")  # a folder


def test_a_header_claiming_terabytes_is_refused_before_allocating(tmp_path):
  path = tmp_path / "huge.npz"
  big = np.lib.format.header_data_from_array_1_0(np.zeros(1))
  big["shape"] = (1 << 40,)  # 8 TiB of float64
  with zipfile.ZipFile(path, "w") as z, z.open("header.npy", "w") as f:
    np.lib.format.write_array_header_1_0(f, big)
    f.write(b"\0" * 64)
  _refused(path, "claims 8796093022208 bytes")


def test_an_encrypted_or_unsupported_zip_member_is_refused(tmp_path):
  path = _saved(tmp_path)
  raw = bytearray(path.read_bytes())
  # General-purpose flag bit 0 (encrypted) of the first local header and its central entry.
  raw[6] |= 0x01
  cd = bytes(raw).rfind(b"PK\x01\x02", 0, len(raw))
  first_cd = bytes(raw).find(b"PK\x01\x02")
  for at in {first_cd, cd}:
    raw[at + 8] |= 0x01
  (tmp_path / "enc.npz").write_bytes(bytes(raw))
  _refused(tmp_path / "enc.npz", "unreadable or corrupt")
  raw = bytearray(path.read_bytes())
  raw[8] = 99  # compression method 99 (AES): NotImplementedError in zipfile
  raw[first_cd + 10] = 99
  (tmp_path / "method.npz").write_bytes(bytes(raw))
  _refused(tmp_path / "method.npz", "unreadable or corrupt")


# Edits of a consistent file (checksums recomputed after the edit): only validation catches them.
_CONTENT_CASES = {
  "nan_command_bound": (None, lambda a: a.update(command_hi=np.full_like(a["command_hi"], np.nan))),
  "lo_above_hi": (
    None,
    lambda a: a.update(command_lo=a["command_hi"] + 1.0),
  ),
  "zero_control_rate": (lambda h: h["rates"].update(control_rate=0), None),
  "negative_sample_rate": (lambda h: h["rates"].update(sample_rate=-100.0), None),
  "one_member": (
    lambda h: None,
    lambda a: a.update(
      initial_ensemble=a["initial_ensemble"][:1], prior_weights=a["prior_weights"][:1]
    ),
  ),
  "negative_noise": (
    None,
    lambda a: a.update(observation_noise=-np.abs(a["observation_noise"])),
  ),
  "knee_channel_99": (lambda h: h["cost"]["channels"].update(knee=[99]), None),
  "observed_index_out_of_range": (
    None,
    lambda a: a.update(observed_index=np.array([0, 1, 2, 42], np.int32)),
  ),
  "nan_ensemble": (
    None,
    lambda a: a["initial_ensemble"].__setitem__((0, 3), np.nan),
  ),
  "wrong_basis_centers": (
    None,
    lambda a: a.update(basis_centers=a["basis_centers"][:2]),
  ),
  "string_rate": (lambda h: h["rates"].update(sample_rate="100"), None),
  "negative_iterations": (lambda h: h["mpc"].update(iterations=-1), None),
  "missing_array": (None, lambda a: a.pop("learning_rates")),
  "channel_lists_differ": (lambda h: h["channels"]["units"].pop(), None),
  "string_relock_window": (lambda h: h["relock"].update(lock_window_strides="0.25"), None),
  "negative_relock_threshold": (lambda h: h["relock"].update(innovation_threshold=-1.0), None),
  "unknown_relock_entry": (lambda h: h["relock"].update(lock_windw_strides=0.25), None),
  "string_relock_enabled": (lambda h: h["relock"].update(enabled="false"), None),
}
_CONTENT_MESSAGES = {
  "nan_command_bound": "array 'command_hi' holds non-finite values",
  "lo_above_hi": "command bounds .*expected lo < hi",
  "zero_control_rate": "rates.control_rate is 0, expected > 0",
  "negative_sample_rate": "rates.sample_rate is -100.0, expected > 0",
  "one_member": "ensemble of 1 member",
  "negative_noise": "every noise must be > 0",
  "knee_channel_99": r"cost.channels.knee is \[99\]",
  "observed_index_out_of_range": "'observed_index' holds .*outside the 7 channels",
  "nan_ensemble": "array 'initial_ensemble' holds non-finite values",
  "wrong_basis_centers": r"array 'basis_centers' has shape \(2,\), expected \(5,\)",
  "string_rate": "rates.sample_rate is '100', expected a finite number",
  "negative_iterations": "mpc.iterations is -1",
  "missing_array": "array 'learning_rates' is missing",
  "channel_lists_differ": "channels: 7 names, 7 groups, 6 units",
  "string_relock_window": "relock.lock_window_strides is '0.25', expected a finite number",
  "negative_relock_threshold": "relock.innovation_threshold is -1.0, expected > 0",
  "unknown_relock_entry": r"relock has unknown entries \['lock_windw_strides'\]",
  "string_relock_enabled": "relock.enabled is 'false', expected true or false",
}


@pytest.mark.parametrize("case", sorted(_CONTENT_CASES))
def test_contents_are_validated_after_the_checksums(tmp_path, case):
  header, arrays = runtime.read(_saved(tmp_path))
  header = json.loads(json.dumps(header))
  arrays = {k: v.copy() for k, v in arrays.items()}
  edit_header, edit_arrays = _CONTENT_CASES[case]
  for k in ("arrays", "header_sha256", "format", "schema_version"):
    header.pop(k)
  if edit_header:
    edit_header(header)
  if edit_arrays:
    edit_arrays(arrays)
  runtime.write(tmp_path / "edited.npz", header, arrays)
  runtime.read(tmp_path / "edited.npz")  # the checksums are consistent
  _refused(tmp_path / "edited.npz", _CONTENT_MESSAGES[case])
  with pytest.raises(ControllerFileError, match=_CONTENT_MESSAGES[case]):
    DeviceController(*runtime.read(tmp_path / "edited.npz"))  # the constructor checks too
