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
  import mpipjax
  from mpipjax import xla_flags
  from mpipjax.sim import model as M
  from mpipjax.sim import rollout as R
  m = M.build_model(M.ModelConfig())
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    R.make_rollout(m, M.ModelConfig(), R.constant_human, R.constant_prosthesis,
                   R.RolloutConfig(chunk_steps=4, record_every=2))
  warned = any("concurrency-optimized scheduler" in str(w.message) for w in caught)
  print("RESULT", os.environ["XLA_FLAGS"], xla_flags.SCHEDULER_OFF, warned)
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


def test_import_sets_the_flag_before_jax_starts_and_rollouts_warn_when_too_late():
  assert _run("mpipjax_first") == [f"{FLAG}=false", "True", "False"]
  # JAX started first: the flag is in the environment but not in effect, and the rollout says so
  assert _run("jax_first") == [f"{FLAG}=false", "False", "True"]
  # set in the shell before Python started: in effect, even though JAX started first
  assert _run("jax_first", f"{FLAG}=false") == [f"{FLAG}=false", "True", "False"]
