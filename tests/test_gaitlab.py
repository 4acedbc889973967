"""Gait-lab import (mpipjax.gaitlab): C3D written by ezc3d, OpenSim .mot/.sto and CSV files of
known contents read back to float tolerance, strides cut at known heel strikes (exact indices),
the inverse-dynamics knee load against closed forms, and one-line errors for bad inputs."""

import dataclasses
import os

import numpy as np
import pytest

from mpipjax import config, synthetic
from mpipjax.data import Demonstrations
from mpipjax.gaitlab import c3d, csvfile, importer, knee_load, opensim
from mpipjax.gaitlab.trial import Trial

RATE = 100.0
T = 420
STRIKES = np.array([30, 140, 255, 365])  # right heel strikes (samples)
STANCE = 60  # samples of stance after each strike


def vertical_force(t):
  """Known vertical GRF (N): 300 + 400 sin over each stance, 0 in swing; it jumps above any
  threshold below 300 N at the heel-strike sample itself."""
  f = np.zeros_like(t)
  for s in STRIKES / RATE:
    on = (t >= s - 1e-9) & (t < s + STANCE / RATE - 1e-9)
    f[on] = 300.0 + 400.0 * np.sin(np.pi * (t[on] - s) / (STANCE / RATE))
  return f


def gaitlab(channels, **sections):
  """A [gaitlab] section from plain dicts, as a TOML file would give it."""
  return config.from_dict(config.GaitlabConfig, {"channels": channels, **sections}, "gaitlab")


def expected_strides(values):
  return [values[a : b + 1] for a, b in zip(STRIKES[:-1], STRIKES[1:])]


# ---- C3D -------------------------------------------------------------------------------------

RATIO = 10  # analog samples per frame


def write_c3d(path, events=True):
  t = np.arange(T) / RATE
  ta = np.arange(T * RATIO) / (RATE * RATIO)
  knee = np.stack([1000 * np.sin(2 * np.pi * 0.7 * t), 50 + 0 * t, 500 + 10 * np.cos(t)], 1)
  thigh = np.stack([20 * np.sin(2 * np.pi * t), 0 * t, 0 * t], 1)
  grf = np.stack([50 * np.sin(2 * np.pi * ta), 0 * ta, vertical_force(ta)], 1)
  cop = np.stack([100 + 200 * ta, -50 + 0 * ta, 0 * ta], 1)
  ev = [(s / RATE, "Right", "Foot Strike") for s in STRIKES] if events else []
  ev += [(0.5, "Left", "Foot Strike"), (0.9, "Right", "Foot Off")]
  c3d.write(
    path,
    RATE,
    {"RKNE": knee},
    angles={"RThighAngles": thigh},
    analogs={"ProsthesisOffset": (0.05 * np.sin(2 * np.pi * ta), "rad")},
    analog_ratio=RATIO,
    plates=((grf, cop),),
    events=tuple(ev),
  )
  return t, knee, thigh, grf[::RATIO], cop[::RATIO]


C3D_CHANNELS = [
  {"name": "thigh_angle", "source": "RThighAngles_x", "unit": "rad"},
  {"name": "knee_x", "source": "RKNE_x", "unit": "m"},
  {"name": "grf_vertical", "source": "fp1_force_z", "unit": "N"},
  {"name": "load", "group": "latent", "source": "fp1_force_x", "unit": "kN", "scale": 2.0},
  {"name": "ankle_offset", "group": "control", "source": "ProsthesisOffset", "unit": "rad"},
]


def test_c3d_signals_units_and_events_read_back(tmp_path):
  path = str(tmp_path / "walk.c3d")
  t, knee, thigh, grf, cop = write_c3d(path)
  trial = c3d.read(path)
  assert trial.rate == RATE and trial.length == T
  np.testing.assert_allclose(trial.signals["RKNE_x"], knee[:, 0], atol=1e-3)  # float32 in C3D
  np.testing.assert_allclose(trial.signals["RKNE_z"], knee[:, 2], atol=1e-3)
  np.testing.assert_allclose(trial.signals["RThighAngles_x"], thigh[:, 0], atol=1e-4)
  np.testing.assert_allclose(trial.signals["fp1_force_z"], grf[:, 2], atol=1e-3)  # the reaction
  np.testing.assert_allclose(trial.signals["fp1_force_x"], grf[:, 0], atol=1e-3)
  loaded = grf[:, 2] > 1
  np.testing.assert_allclose(trial.signals["fp1_cop_x"][loaded], cop[loaded, 0], atol=1e-3)
  np.testing.assert_allclose(trial.signals["fp1_cop_y"][loaded], cop[loaded, 1], atol=1e-3)
  np.testing.assert_allclose(
    trial.signals["ProsthesisOffset"], 0.05 * np.sin(2 * np.pi * t), atol=1e-7
  )
  assert trial.units["RKNE_x"] == "mm" and trial.units["RThighAngles_x"] == "deg"
  assert trial.units["fp1_force_z"] == "N" and trial.units["ProsthesisOffset"] == "rad"
  np.testing.assert_array_equal(trial.events["heel_strike_r"], STRIKES)
  np.testing.assert_array_equal(trial.events["heel_strike_l"], [50])  # Foot Off is no strike
  # the plate's own sign: +1 leaves ezc3d's load on the plate, the subject's GRF reversed
  np.testing.assert_allclose(c3d.read(path, 1.0).signals["fp1_force_z"], -grf[:, 2], atol=1e-3)


@pytest.mark.parametrize("events", ["file", "force", "auto"])
def test_c3d_import_cuts_strides_at_the_heel_strikes(tmp_path, events):
  path = str(tmp_path / "walk.c3d")
  t, knee, thigh, grf, cop = write_c3d(path)
  cfg = gaitlab(C3D_CHANNELS, strides={"events": events, "force": "fp1_force_z"})
  demos, (summary,) = importer.import_demonstrations([path], cfg)
  assert summary.segmented_by == ("fp1_force_z" if events == "force" else "events")
  assert summary.strides == 3 and summary.heel_strikes == 4 and summary.left_out == 0
  assert demos.schema.names == tuple(c["name"] for c in C3D_CHANNELS)
  assert demos.schema.groups == ("observed",) * 3 + ("latent", "control")
  assert demos.sample_rate == RATE
  values = np.stack(
    [
      np.deg2rad(thigh[:, 0]),
      knee[:, 0] / 1000,
      grf[:, 2],
      2.0 * grf[:, 0] / 1000,
      0.05 * np.sin(2 * np.pi * t),
    ],
    1,
  )
  assert [len(a) for a in demos.trajectories] == [111, 116, 111]
  tol = 2e-6 * np.abs(values).max(0) + 1e-7  # C3D stores float32
  for got, want in zip(demos.trajectories, expected_strides(values), strict=True):
    assert np.all(np.abs(got - want) <= tol), np.abs(got - want).max(0)


def test_c3d_without_events_needs_a_force_signal(tmp_path):
  path = str(tmp_path / "walk.c3d")
  write_c3d(path, events=False)
  with pytest.raises(ValueError, match=r"gaitlab.strides.force: .* has no heel_strike_r events"):
    importer.import_demonstrations([path], gaitlab(C3D_CHANNELS))
  with pytest.raises(ValueError, match=r"gaitlab.strides.events: 'file', but"):
    importer.import_demonstrations([path], gaitlab(C3D_CHANNELS, strides={"events": "file"}))
  cfg = gaitlab(C3D_CHANNELS, strides={"force": "fp1_force_z", "max_stride": 1.12})
  demos, (summary,) = importer.import_demonstrations([path], cfg)
  # the 115-sample stride (1.15 s) is longer than max_stride: left out, and counted
  assert summary.strides == 2 and summary.left_out == 1
  assert [len(a) for a in demos.trajectories] == [111, 111]


# ---- OpenSim .mot / .sto ------------------------------------------------------------------------


def write_opensim(folder):
  t = np.arange(T) / RATE
  hip = 25 * np.cos(2 * np.pi * t)
  offset = 0.02 * np.sin(2 * np.pi * t)
  opensim.write(
    folder / "ik.mot",
    t,
    {"hip_flexion_r": hip, "pelvis_tx": 1.2 * t, "prosthesis_offset": offset},
    name="Coordinates",
  )
  t_grf = np.arange(T * 10) / (RATE * 10)  # 1000 Hz force plates
  opensim.write(
    folder / "grf.mot",
    t_grf,
    {"ground_force_vy": vertical_force(t_grf), "ground_force_px": 0.3 + 0.1 * t_grf},
    in_degrees=False,
  )
  knee_fy = -(2.5 * vertical_force(t) + 100.0)
  opensim.write(
    folder / "jr.sto",
    t,
    {"walker_knee_r_on_tibia_r_in_tibia_r_fy": knee_fy},
    name="JointReaction",
    in_degrees=False,
  )
  return t, hip, offset, knee_fy


MOT_CHANNELS = [
  {"name": "hip_angle", "source": "hip_flexion_r", "unit": "rad"},
  {"name": "cop_x", "source": "ground_force_px", "unit": "mm"},
  {"name": "grf", "source": "ground_force_vy", "unit": "N"},
  {
    "name": "knee_force",
    "group": "latent",
    "source": "walker_knee_r_on_tibia_r_in_tibia_r_fy",
    "unit": "N",
    "scale": -1.0,
  },
  # the header's inDegrees=yes would call the offset degrees: its unit is given
  {
    "name": "ankle_offset",
    "group": "control",
    "source": "prosthesis_offset",
    "unit": "rad",
    "source_unit": "rad",
  },
]


def test_opensim_reader_units_from_the_header_and_the_labels(tmp_path):
  t, hip, offset, knee_fy = write_opensim(tmp_path)
  ik = opensim.read(tmp_path / "ik.mot")
  assert ik.rate == pytest.approx(RATE) and ik.length == T
  np.testing.assert_array_equal(ik.signals["hip_flexion_r"], hip)  # repr round trip: exact
  assert ik.units == {"hip_flexion_r": "deg", "pelvis_tx": "m", "prosthesis_offset": "deg"}
  grf = opensim.read(tmp_path / "grf.mot")
  assert grf.rate == pytest.approx(1000.0)
  assert grf.units == {"ground_force_vy": "N", "ground_force_px": "m"}
  jr = opensim.read(tmp_path / "jr.sto")
  assert jr.units == {"walker_knee_r_on_tibia_r_in_tibia_r_fy": "N"}
  np.testing.assert_array_equal(jr.signals["walker_knee_r_on_tibia_r_in_tibia_r_fy"], knee_fy)


def test_opensim_files_of_one_trial_joined_and_cut(tmp_path):
  t, hip, offset, knee_fy = write_opensim(tmp_path)
  spec = "+".join(str(tmp_path / f) for f in ("ik.mot", "grf.mot", "jr.sto"))
  cfg = gaitlab(MOT_CHANNELS, strides={"force": "ground_force_vy"})
  demos, (summary,) = importer.import_demonstrations([spec], cfg)
  assert summary.heel_strikes == 4 and summary.strides == 3 and summary.rate == pytest.approx(RATE)
  values = np.stack(
    [np.deg2rad(hip), 1000 * (0.3 + 0.1 * t), vertical_force(t), -knee_fy, offset], 1
  )
  for got, want in zip(demos.trajectories, expected_strides(values), strict=True):
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


# ---- CSV -----------------------------------------------------------------------------------------

CSV_CHANNELS = [
  {"name": "heel_force", "source": "heel_force", "unit": "N"},
  {"name": "thigh_angle", "source": "thigh_angle", "unit": "rad"},
  {"name": "knee_force", "group": "latent", "source": "knee_force", "unit": "N"},
  {"name": "ankle_offset", "group": "control", "source": "ankle_offset", "unit": "rad"},
]


def write_csv(path, shift=0.0, rate=RATE):
  t = np.arange(int(T * rate / RATE)) / rate
  cols = {
    "heel_force": vertical_force(t),
    "thigh_angle": 20 * np.sin(2 * np.pi * t + shift),
    "knee_force": 2 * vertical_force(t) + 5,
    "ankle_offset": 0.01 * np.cos(2 * np.pi * t) + shift,
  }
  csvfile.write(path, t, cols, {"heel_force": "N", "thigh_angle": "deg", "knee_force": "kN"})
  return cols


def test_csv_folder_is_one_trial_per_file(tmp_path):
  folder = tmp_path / "trials"
  folder.mkdir()
  a = write_csv(folder / "a.csv")
  b = write_csv(folder / "b.csv", shift=0.1)
  (folder / "notes.txt").write_text("not a trial")  # other files are no trials
  cfg = gaitlab(
    [dict(c, source_unit="rad") if c["name"] == "ankle_offset" else c for c in CSV_CHANNELS],
    strides={"force": "heel_force", "threshold": 100.0, "off_threshold": 50.0},
  )
  demos, summaries = importer.import_demonstrations([str(folder)], cfg)
  assert [os.path.basename(s.source) for s in summaries] == ["a.csv", "b.csv"]
  assert len(demos) == 6
  for k, cols in enumerate((a, b)):
    values = np.stack(
      [
        cols["heel_force"],
        np.deg2rad(cols["thigh_angle"]),
        1000 * cols["knee_force"],
        cols["ankle_offset"],
      ],
      1,
    )
    for got, want in zip(demos.trajectories[3 * k : 3 * k + 3], expected_strides(values)):
      np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_a_demonstrations_csv_folder_is_taken_as_it_is(tmp_path):
  demos = synthetic.cyclic_demos(3, seed=1, mean_length=40)
  demos.save_csv(tmp_path / "demos")
  got, (summary,) = importer.import_demonstrations([str(tmp_path / "demos")], gaitlab([]))
  assert got.schema == demos.schema and summary.segmented_by == "demonstrations"
  for x, y in zip(got.trajectories, demos.trajectories, strict=True):
    np.testing.assert_allclose(x, y, rtol=1e-15)


def test_imported_demonstrations_round_trip_through_npz(tmp_path):
  write_csv(tmp_path / "a.csv")
  cfg = gaitlab(
    CSV_CHANNELS[:3] + [dict(CSV_CHANNELS[3], source_unit="rad")], strides={"force": "heel_force"}
  )
  demos, _ = importer.import_demonstrations([str(tmp_path / "a.csv")], cfg)
  demos.save_npz(tmp_path / "d.npz")
  back = Demonstrations.load_npz(tmp_path / "d.npz")
  assert back.schema == demos.schema and len(back) == 3
  for x, y in zip(back.trajectories, demos.trajectories):
    np.testing.assert_array_equal(x, y)


# ---- errors: one line, naming the argument and what was expected --------------------------------


def _error(inputs, cfg):
  with pytest.raises(ValueError) as info:
    importer.import_demonstrations(inputs, cfg)
  message = str(info.value)
  assert "\n" not in message
  return message


def test_bad_inputs_are_one_line_errors(tmp_path):
  write_csv(tmp_path / "a.csv")
  good = [dict(c, source_unit="rad") if c["name"] == "ankle_offset" else c for c in CSV_CHANNELS]
  strides = {"force": "heel_force"}
  cfg = gaitlab(good, strides=strides)
  csv_path = str(tmp_path / "a.csv")
  assert "no such file" in _error([str(tmp_path / "nope.c3d")], cfg)
  (tmp_path / "x.txt").write_text("1,2")
  assert "expected one of .c3d, .mot, .sto, .csv" in _error([str(tmp_path / "x.txt")], cfg)
  wrong = [dict(good[0], source="heel_froce")] + good[1:]
  msg = _error([csv_path], gaitlab(wrong, strides=strides))
  assert "gaitlab.channels[0] ('heel_force').source: no signal 'heel_froce'" in msg
  assert "heel_force" in msg.split("its signals:")[1]  # the valid names are listed
  bad_unit = [dict(good[0], unit="rad")] + good[1:]
  msg = _error([csv_path], gaitlab(bad_unit, strides=strides))
  assert "gaitlab.channels[0] ('heel_force').unit" in msg and "cannot convert 'N'" in msg
  unknown = [good[0], dict(good[1], unit="furlong")] + good[2:]
  assert "unknown unit 'furlong'" in _error([csv_path], gaitlab(unknown, strides=strides))
  no_unit = [good[0], good[1], good[2], dict(good[3], source_unit="")]  # ankle_offset states none
  assert "cannot convert '' (dimensionless) to 'rad'" in _error(
    [csv_path], gaitlab(no_unit, strides=strides)
  )
  assert "gaitlab.channels: no channel mapping" in _error([csv_path], gaitlab([], strides=strides))
  # NaN: in a CSV cell, and in a .mot column (read, then refused by the mapping)
  text = (tmp_path / "a.csv").read_text().splitlines()
  text[5] = text[5].replace(text[5].split(",")[2], "nan", 1)
  (tmp_path / "nan.csv").write_text("\n".join(text) + "\n")
  msg = _error([str(tmp_path / "nan.csv")], cfg)
  assert "line 6, column 'thigh_angle': expected a finite number, got 'nan'" in msg
  hip = 25 * np.cos(np.arange(T) / RATE)
  hip[77] = np.nan
  opensim.write(tmp_path / "ik.mot", np.arange(T) / RATE, {"hip_flexion_r": hip})
  mot = gaitlab([{"name": "hip", "source": "hip_flexion_r", "unit": "rad"}] + good[2:3])
  msg = _error([str(tmp_path / "ik.mot")], mot)
  assert "gaitlab.channels[0] ('hip')" in msg and "first at 0.770 s (sample 77)" in msg
  # trials at two rates need gaitlab.rate
  write_csv(tmp_path / "fast.csv", rate=200.0)
  msg = _error([csv_path, str(tmp_path / "fast.csv")], cfg)
  assert msg.startswith("gaitlab.rate: the inputs have different rates (100 Hz")
  at_50 = config.from_dict(
    config.GaitlabConfig, {"channels": good, "strides": strides, "rate": 50.0}
  )
  demos, summaries = importer.import_demonstrations([csv_path, str(tmp_path / "fast.csv")], at_50)
  assert demos.sample_rate == 50.0 and [s.rate for s in summaries] == [50.0, 50.0]
  assert [s.strides for s in summaries] == [3, 3]
  # a trial whose force never crosses the threshold has no stride: an error, not nothing
  high = gaitlab(good, strides={"force": "heel_force", "threshold": 5000.0, "off_threshold": 10.0})
  assert "no stride of 0.2-3 s between its 0 r heel strike(s)" in _error([csv_path], high)


def test_bad_config_values_name_the_key():
  with pytest.raises(ValueError, match=r"gaitlab.strides.off_threshold: expected 0 <= off"):
    gaitlab([], strides={"threshold": 10.0, "off_threshold": 20.0})
  with pytest.raises(ValueError, match=r"unknown config key 'gaitlab.channels\[0\].sorce'"):
    gaitlab([{"name": "a", "sorce": "b"}])
  with pytest.raises(ValueError, match=r"gaitlab.channels: duplicate channel names \['a'\]"):
    gaitlab([{"name": "a", "source": "x"}, {"name": "a", "source": "y"}])
  with pytest.raises(ValueError, match=r"gaitlab.inverse_dynamics.grf: expected three signals"):
    gaitlab([], inverse_dynamics={"enabled": True, "grf": ["fz"]})


# ---- the knee load by inverse dynamics ----------------------------------------------------------

BODY = 80.0
GRF = 900.0
COP_X = 0.12  # m in front of the knee and ankle


def _limb_trial(accel=0.0, up="z", n=50):
  """A vertical shank and a flat foot translating with constant vertical acceleration `accel`,
  on a constant vertical GRF at a fixed COP; points in metres, z up (or OpenSim's y up)."""
  t = np.arange(n) / RATE
  rise = 0.5 * accel * t**2
  pts = {
    "knee": (0.0, 0.0, 0.50),
    "ankle": (0.0, 0.0, 0.10),
    "heel": (-0.05, 0.0, 0.03),
    "toe": (0.15, 0.0, 0.03),
    "cop": (COP_X, 0.0, 0.0),
  }
  signals, units = {}, {}
  for name, (x, y, z) in pts.items():
    moving = name != "cop"
    xyz = np.stack([x + 0 * t, y + 0 * t, z + (rise if moving else 0 * t)], 1)
    if up == "y":  # OpenSim: x forward, y up, z right; our y (left) is its -z
      xyz = np.stack([xyz[:, 0], xyz[:, 2], -xyz[:, 1]], 1)
    for a, axis in enumerate("xyz"):
      signals[f"{name}_{axis}"], units[f"{name}_{axis}"] = 1000 * xyz[:, a], "mm"
  force = np.array([0.0, 0.0, GRF]) if up == "z" else np.array([0.0, GRF, 0.0])
  for a, axis in enumerate("xyz"):
    signals[f"grf_{axis}"], units[f"grf_{axis}"] = force[a] + 0 * t, "N"
  section = {"enabled": True, "body_mass": BODY, "up": up}
  for p in ("grf", "cop", "knee", "ankle", "heel", "toe"):
    section[p] = [f"{p}_{a}" for a in "xyz"]
  cfg = config.from_dict(config.KneeInverseDynamics, section, "gaitlab.inverse_dynamics")
  return Trial("limb", RATE, signals, units), cfg


@pytest.mark.parametrize("accel", [0.0, 2.5, -4.0])
@pytest.mark.parametrize("up", ["z", "y"])
def test_knee_force_by_inverse_dynamics_matches_the_closed_form(accel, up):
  trial, cfg = _limb_trial(accel, up)
  loads = knee_load.knee_loads(trial, cfg)
  m_foot, m_shank = cfg.foot_mass * BODY, cfg.shank_mass * BODY
  # Newton on foot + shank: F_knee + GRF + (m_f + m_s) g = (m_f + m_s) a, compressive = -F_z
  want = GRF - (m_foot + m_shank) * (9.81 + accel)
  np.testing.assert_allclose(loads["knee_force_id_vertical_r"][0], want, rtol=1e-9)
  np.testing.assert_allclose(loads["knee_force_id_z_r"][0], -want, rtol=1e-9)
  np.testing.assert_allclose(loads["knee_force_id_x_r"][0], 0.0, atol=1e-9)
  # Moments about the knee: the foot's weight at its COM (0.05 m forward) and the GRF at the
  # COP; the shank's COM is straight below the knee. M_knee . (0, -1, 0):
  foot_com_x = 0.5 * (-0.05 + 0.15)
  moment = foot_com_x * m_foot * (9.81 + accel) - COP_X * GRF
  np.testing.assert_allclose(loads["knee_moment_id_sagittal_r"][0], moment, rtol=1e-9)


def test_knee_load_signals_feed_the_mapping_and_refuse_gaps():
  trial, cfg = _limb_trial(0.0)
  with_id = knee_load.with_knee_loads(trial, cfg)
  assert with_id.units["knee_force_id_vertical_r"] == "N"
  assert "knee_force_id_vertical_r" not in trial.signals
  broken = dict(trial.signals)
  broken["ankle_z"] = broken["ankle_z"].copy()
  broken["ankle_z"][9] = np.nan
  with pytest.raises(ValueError, match=r"gaitlab.inverse_dynamics.ankle: 1 sample\(s\) of limb"):
    knee_load.knee_loads(Trial("limb", RATE, broken, trial.units), cfg)


def test_marker_low_pass_tames_the_differentiated_noise():
  trial, cfg = _limb_trial(0.0, n=200)
  rng = np.random.default_rng(3)
  noisy = {
    k: v + (rng.normal(0, 0.5, v.shape) if k.split("_")[0] in ("knee", "ankle") else 0)
    for k, v in trial.signals.items()
  }
  trial = Trial("limb", RATE, noisy, trial.units)
  want = GRF - (cfg.foot_mass + cfg.shank_mass) * BODY * 9.81
  raw = knee_load.knee_loads(trial, cfg)["knee_force_id_vertical_r"][0]
  filtered_cfg = dataclasses.replace(cfg, marker_cutoff=6.0)
  filtered = knee_load.knee_loads(trial, filtered_cfg)["knee_force_id_vertical_r"][0]
  err_raw, err_filtered = np.std(raw - want), np.std(filtered[20:-20] - want)
  assert err_raw > 10.0 and err_filtered < err_raw / 10
  with pytest.raises(ValueError, match=r"marker_cutoff: expected below half the rate of limb"):
    knee_load.knee_loads(trial, dataclasses.replace(cfg, marker_cutoff=60.0))
