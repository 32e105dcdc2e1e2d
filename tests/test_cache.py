"""hbm.cache: where the persistent compilation cache goes, how it is turned off, and that a
compiled program lands there. Each case runs in a fresh interpreter: the cache is per process."""

import json
import os
import subprocess
import sys

PROBE = """
import json, os, sys, warnings
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    import hbm.cache
    got = hbm.cache.enable()
    if sys.argv[1:] == ["compile"]:
        import jax, jax.numpy as jnp
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
        jax.jit(lambda x: jnp.sin(x) * 2.0)(jnp.ones(3)).block_until_ready()
print(json.dumps({"folder": None if got is None else str(got), "jax_imported": "jax" in sys.modules,
                  "env": os.environ.get("JAX_COMPILATION_CACHE_DIR"), "warnings": [str(x.message) for x in w]}))
"""


def _probe(env, *args):
    base = {k: v for k, v in os.environ.items() if k not in ("GRASP_HBM_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    out = subprocess.run([sys.executable, "-c", PROBE, *args], env={**base, **env}, capture_output=True,
                         text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_default_folder_is_per_machine_under_xdg_cache(tmp_path):
    r = _probe({"XDG_CACHE_HOME": str(tmp_path)})
    assert r["folder"].startswith(str(tmp_path / "grasp-hbm" / "jax")) and r["folder"] != str(tmp_path)
    assert not r["jax_imported"], "enabling the cache must not import JAX"
    assert r["env"] == r["folder"]  # child processes (notebook kernels) inherit it


def test_off_and_users_own_folder_and_an_unwritable_one(tmp_path):
    for off in ("off", "0", "FALSE"):
        r = _probe({"GRASP_HBM_CACHE": off, "XDG_CACHE_HOME": str(tmp_path)})
        assert r["folder"] is None and r["env"] is None
    assert not (tmp_path / "grasp-hbm").exists()
    own = tmp_path / "mine"
    r = _probe({"JAX_COMPILATION_CACHE_DIR": str(own)})
    assert r["folder"] == str(own)
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    r = _probe({"GRASP_HBM_CACHE": str(blocker)})
    assert r["folder"] is None and r["env"] is None
    assert any("compilation cache off" in w and str(blocker) in w for w in r["warnings"])
    assert blocker.read_text() == "not a folder"


def test_a_compiled_program_is_written_and_found_by_the_next_process(tmp_path):
    r1 = _probe({"GRASP_HBM_CACHE": str(tmp_path)}, "compile")
    entries = sorted(p.name for p in (tmp_path).rglob("*") if p.is_file())
    assert r1["folder"].startswith(str(tmp_path)) and entries, "nothing was written to the cache"
    r2 = _probe({"GRASP_HBM_CACHE": str(tmp_path)}, "compile")
    assert r2["folder"] == r1["folder"]
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == entries  # a hit adds no entry


def test_off_writes_nothing_even_into_a_folder_the_user_set_for_jax(tmp_path):
    """GRASP_HBM_CACHE=off beside JAX_COMPILATION_CACHE_DIR: no program is written there, whether
    JAX is imported before the cache is decided or after (found by review: it was written)."""
    own = tmp_path / "jax-own"
    r = _probe({"GRASP_HBM_CACHE": "off", "JAX_COMPILATION_CACHE_DIR": str(own)}, "compile")
    assert r["folder"] is None
    assert not own.exists() or not any(p.is_file() for p in own.rglob("*"))
    early = PROBE.replace("    import hbm.cache\n", "    import jax\n    import hbm.cache\n")
    base = {k: v for k, v in os.environ.items() if k not in ("GRASP_HBM_CACHE", "JAX_COMPILATION_CACHE_DIR")}
    subprocess.run([sys.executable, "-c", early, "compile"], check=True, capture_output=True, text=True,
                   env={**base, "GRASP_HBM_CACHE": "off", "JAX_COMPILATION_CACHE_DIR": str(own)})
    assert not own.exists() or not any(p.is_file() for p in own.rglob("*"))
