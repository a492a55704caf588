"""The gcjax command line: JSON keys and values, readable output, one-line errors with exit status 2."""

import json

import pytest

from gcjax import contact_parameters, material
from gcjax.cli import main


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_contact_json_matches_library(capsys):
    code, out, _ = run(capsys, "contact", "SS440C", "al2017", "--json")
    assert code == 0
    data = json.loads(out)
    p = contact_parameters(material("ss440c"), material("al2017"), 3.175e-3, 3.175e-3)
    keys = ["effective_modulus", "effective_radius", "yield_stress", "delta_y", "force_y", "delta_p", "force_p",
            "stiffness", "alpha", "beta", "c1", "c2"]
    assert sorted(data) == sorted(keys)
    for key in keys:
        assert data[key] == pytest.approx(float(getattr(p, key)), rel=1e-15)
    assert data["stiffness"] == pytest.approx(1.1558e7, rel=1e-4)


def test_contact_table_and_plot(capsys, tmp_path):
    path = tmp_path / "curve.png"
    code, out, _ = run(capsys, "contact", "ss302", "--plot", str(path))
    assert code == 0 and "force_p" in out and path.stat().st_size > 10_000


def test_collide_json(capsys):
    code, out, _ = run(capsys, "collide", "ss302", "--velocity", "1", "--law", "hertz", "--json")
    data = json.loads(out)
    assert code == 0 and sorted(data) == ["contact_time", "max_overlap", "peak_force", "restitution"]
    assert data["contact_time"] == pytest.approx(19.488e-6, rel=1e-4)
    assert data["peak_force"] == pytest.approx(99.47, rel=1e-3)
    code, out, _ = run(capsys, "collide", "ss440c", "--velocity", "10", "--wall", "--json")
    assert code == 0 and 0 < json.loads(out)["restitution"] < 1


@pytest.mark.parametrize("argv,word", [
    (["collide", "steel", "--velocity", "1"], "unknown material"),
    (["collide", "ss302", "--velocity", "-2"], "--velocity"),
    (["collide", "ss302"], "--velocity"),
    (["contact", "ss302", "--radius", "0"], "--radius"),
    (["nonsense"], "invalid choice"),
    (["droptower", "--cells", "5"], "--cells must be >= 6"),
    (["bench", "--kernel-variant", "no_such_bonds.cc"], "kernel variant source: 'no_such_bonds.cc' is not a file"),
    (["bench", "--kernel-variant", "x.cc", "--only", "peers"], "--only and --kernel-variant"),
])
def test_bad_arguments_one_line_exit_2(capsys, argv, word):
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert out == "" and err.count("\n") == 1 and word in err and "Traceback" not in err


def test_repeated_command_reuses_the_persistent_compilation_cache(tmp_path):
    import os
    import subprocess
    import sys

    scene = tmp_path / "chain.toml"
    scene.write_text('[lattice]\nkind = "chain"\nlayers = 6\n[materials]\nnames = ["ss302"]\n'
                     '[drive]\nforce_per_contact = "2Fp"\nduration = 1e-5\n[run]\nduration = 2e-5\n')

    def run(**env):  # JAX_LOG_COMPILES makes jax log every persistent-cache hit
        environment = {k: v for k, v in os.environ.items() if not k.startswith("GCJAX_CACHE")}
        environment.update(JAX_LOG_COMPILES="1", **env)
        done = subprocess.run([sys.executable, "-m", "gcjax.cli", "run", str(scene), "--out", str(tmp_path / "o")],
                              capture_output=True, text=True, env=environment, timeout=300)
        assert done.returncode == 0, done.stderr
        # jaxlib's spurious "could lead to SIGILL" lines for each program loaded (CPUs with AVX-512) are silenced
        assert "cpu_aot_loader" not in done.stderr, done.stderr
        return done.stderr.count("Persistent compilation cache hit")

    home = tmp_path / "home"  # the default place: $XDG_CACHE_HOME/gcjax/jax
    assert run(XDG_CACHE_HOME=str(home)) == 0 and any((home / "gcjax" / "jax").iterdir())  # compiled and stored
    assert run(XDG_CACHE_HOME=str(home)) >= 1  # the repeated command loads what it compiled
    off = tmp_path / "off"  # GCJAX_CACHE=0: nothing stored, nothing loaded
    assert run(XDG_CACHE_HOME=str(off), GCJAX_CACHE="0") == 0 and not (off / "gcjax").exists()


def test_compilation_cache_directory_choice(monkeypatch, tmp_path):
    from gcjax.cli import compilation_cache_dir

    for name in ("GCJAX_CACHE", "GCJAX_CACHE_DIR"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compilation_cache_dir() == str(tmp_path / "gcjax" / "jax")  # on by default
    assert compilation_cache_dir(measuring=True) is None  # gcjax bench: only when asked for
    monkeypatch.setenv("GCJAX_CACHE", "0")
    assert compilation_cache_dir() is None
    monkeypatch.setenv("GCJAX_CACHE", "1")
    assert compilation_cache_dir(measuring=True) == str(tmp_path / "gcjax" / "jax")
    monkeypatch.setenv("GCJAX_CACHE_DIR", str(tmp_path / "mine"))
    assert compilation_cache_dir() == compilation_cache_dir(measuring=True) == str(tmp_path / "mine")


def test_cli_gives_batches_one_device_per_core():
    import os
    import subprocess
    import sys

    code = ("from gcjax.cli import main; import jax; assert main(['contact', 'ss302', '--json']) == 0; "
            "print('devices', jax.local_device_count())")

    def devices(**env):
        environment = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "GCJAX_HOST_DEVICES")}
        environment.update(env)
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environment,
                             timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        return int(out.stdout.split("devices")[-1])

    assert devices() == min(os.cpu_count(), 8)
    assert devices(GCJAX_HOST_DEVICES="1") == 1


@pytest.mark.slow  # ~15 s: one small drop tower
def test_droptower_command_reports_the_struck_spheres(capsys):
    code, out, _ = run(capsys, "droptower", "--cells", "6", "--json")
    data = json.loads(out)
    assert code == 0 and data["struck"] == 19 and data["particles"] == 72
    assert len(data["force"]) == len(data["time"]) and max(data["force"]) == pytest.approx(data["peak_force"])


def test_kernel_variant_without_the_kernel_is_one_line_exit_2(capsys, monkeypatch):
    """gcjax bench --kernel-variant where the compiled bond kernel is off says so in one line, with the reason."""
    from gcjax import _kernel

    monkeypatch.setattr(_kernel, "available", lambda: False)
    monkeypatch.setattr(_kernel, "status", lambda: "off (GCJAX_KERNEL=0)")
    code, out, err = run(capsys, "bench", "--kernel-variant", "my_bonds.cc")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "compiled bond kernel is not available here: off (GCJAX_KERNEL=0)" in err and "Traceback" not in err
