"""mpipjax turns XLA CPU's concurrency-optimized scheduler off (it deadlocked batched MJX)."""

import os
import subprocess
import sys
import textwrap

from mpipjax import xla_flags

FLAG = xla_flags.CPU_SCHEDULER_FLAG


def test_flag_added_to_other_flags_and_user_setting_kept():
  assert xla_flags.with_cpu_scheduler_off("") == f"{FLAG}=false"
  assert (
    xla_flags.with_cpu_scheduler_off(" --xla_force_host_platform_device_count=2 ")
    == f"--xla_force_host_platform_device_count=2 {FLAG}=false"
  )
  assert xla_flags.with_cpu_scheduler_off(f"{FLAG}=true") == f"{FLAG}=true"  # the user decides
  assert xla_flags.with_cpu_scheduler_off(FLAG) == FLAG
  assert (
    xla_flags.with_cpu_scheduler_off(f"{FLAG}_x=1") == f"{FLAG}_x=1 {FLAG}=false"
  )  # another flag


def test_scheduler_off_reads_the_last_setting():
  assert xla_flags.scheduler_off(f"{FLAG}=false")
  assert not xla_flags.scheduler_off("")
  assert not xla_flags.scheduler_off(f"{FLAG}=true")
  assert not xla_flags.scheduler_off(FLAG)  # a bare boolean flag means true
  assert not xla_flags.scheduler_off(f"{FLAG}=false --xla_cpu_use_xnnpack=true {FLAG}=true")
  assert xla_flags.scheduler_off(f"{FLAG}=true {FLAG}=0")


SCRIPT = textwrap.dedent("""
  import os, sys, warnings
  if sys.argv[1] == "jax_first":
    import jax
    jax.devices()  # JAX's backend starts before mpipjax is imported
  from mpipjax import xla_flags
  configured = xla_flags.configure() if sys.argv[1] == "configure_first" else None
  from mpipjax.sim import engines, model, step, world
  w = world.make_world(model.ModelConfig(visual_meshes=False))
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    engines.MjxEngine(w, step.RolloutConfig(duration=0.02))
  warned = any("concurrency-optimized scheduler" in str(w.message) for w in caught)
  print("RESULT", os.environ.get("XLA_FLAGS", "-"), configured, warned)
""")


def _run(mode, xla=None):
  env = dict(os.environ, JAX_PLATFORMS="cpu")
  env.pop("XLA_FLAGS", None)
  if xla is not None:
    env["XLA_FLAGS"] = xla
  res = subprocess.run(
    [sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, env=env, timeout=300
  )
  assert res.returncode == 0, res.stderr[-3000:]
  line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")][-1]
  return line.split()[1:]


def test_configure_sets_the_flag_before_jax_starts_and_rollouts_warn_when_too_late():
  # importing mpipjax sets nothing; configure() before JAX starts turns the scheduler off
  assert _run("configure_first") == [f"{FLAG}=false", "True", "False"]
  # JAX started first: too late, the environment is left alone, and the rollout says so
  assert _run("jax_first") == ["-", "None", "True"]
  # set in the shell before Python started: in effect, even though JAX started first
  assert _run("jax_first", f"{FLAG}=false") == [f"{FLAG}=false", "None", "False"]
  # the user's own choice stands, and the rollout warns about it
  assert _run("configure_first", f"{FLAG}=true") == [f"{FLAG}=true", "False", "True"]


def test_importing_mpipjax_changes_no_setting():
  env = dict(os.environ)
  env.pop("XLA_FLAGS", None)
  code = "import os, mpipjax, mpipjax.config; print(os.environ.get('XLA_FLAGS', '-'))"
  res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
  assert res.returncode == 0, res.stderr[-2000:]
  assert res.stdout.strip() == "-"
