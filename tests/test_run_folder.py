"""Run folders that always agree (tissuejax.output.RunFolder) and file-system failures.

* A run's files are staged and published as a unit: killed (SIGKILL) at every write phase, a
  folder is either the old run (without its entry file, once the commit has begun), part of
  the new one without its entry, or the whole new run; ``read_results`` reads a matching set
  or refuses with a message naming the interrupted write; the next run leaves no orphans and
  no stale ``state.h5``.  Commit-only phases are killed for real in forked children of one
  driver process (no JAX work); a real ``run_scene`` is stopped (SIGSTOP) at each of its phases
  to snapshot the folder, then SIGKILLed mid-commit.
* SIGTERM stops ``tissuejax run`` exactly as SIGINT (Ctrl-C) does.
* A read-only folder, ``--out`` naming a file and a file-size limit (``ulimit -f``) give one
  clear line and exit code 5 (``EXIT_FILESYSTEM``), with ``state.h5`` where possible.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from xml.etree import ElementTree as ET

import h5py
import numpy as np
import pytest

from tissuejax import atomic
from tissuejax import mesh as tm
from tissuejax import output
from tissuejax import scene as sc
from tissuejax.cli import EXIT_FILESYSTEM, EXIT_INTERRUPTED, main
from tissuejax.output import OutputError, ResultsError, RunFolder, read_results

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent

# the tiny static beam of test_scene.py (same sizes and solver settings: the compiled solve is shared)
BEAM = """
[scene]
name = "tiny_beam"
kind = "static"

[[body]]
name = "beam"
mesh = { generator = "beam", res = [4, 2, 2] }
material = { E = 50e3, nu = 0.45, rho = 1000.0 }

[[constraint]]
type = "fixed"
nodes = "clamp"

[gravity]
g = [0.0, 0.0, -9.81]

[solver]
linear = "direct"
project = false
rtol = 1e-8
max_iter = 30

[output]
probes = [{ name = "tip_deflection", type = "mean_displacement", nodes = "tip", component = "z" }]
"""


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(TESTS)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def _leftovers(d: Path) -> list[str]:
    return sorted(str(p.relative_to(d)) for p in d.rglob("*") if ".tmp-" in p.name)


def _run_id(p: Path) -> str | None:
    if p.suffix == ".xdmf":
        info = ET.parse(p).getroot().find("./Domain/Information[@Name='run_id']")
        return None if info is None else info.get("Value")
    with h5py.File(p, "r") as h:
        v = h.attrs.get("run_id")
    return None if v is None else str(v)


def write_run(folder: Path, hook=None, *, tag: str, state: bool, plot: bool = True) -> str:
    """A run's files written through a RunFolder (frames pair, optional state, results naming
    its companions, a dummy plot), without any solve; returns the run id.  Also the code of
    the forked children of the kill driver."""
    f = RunFolder(folder, sc.RUN_FILES, entry=sc.FILES["results"], phase_hook=hook)
    m = tm.beam((2, 1, 1))
    with output.XdmfSeriesWriter(f.path / sc.FILES["xdmf"], m, run_id=f.run_id, opener=f.stage_path) as w:
        for k in range(3):
            w.write(0.1 * k, m.nodes + 1e-3 * k)
    companions = {"frames": sc.FILES["xdmf_data"], "xdmf": sc.FILES["xdmf"]}
    if state:
        with f.stage(sc.FILES["state"]) as tmp:
            output.save_state(tmp, t=0.2, x=m.nodes, step=2, reason=tag, run_id=f.run_id)
        companions["state"] = sc.FILES["state"]
    if plot:
        with f.stage(sc.FILES["plot"]) as tmp:
            tmp.write_bytes(tag.encode())
    with f.stage(sc.FILES["results"]) as tmp:
        output.write_results(tmp, times=[0.0, 0.1, 0.2], message=tag, status="interrupted" if state else "completed", run_id=f.run_id, run_files=companions)
    f.commit()
    return f.run_id


def assert_consistent(d: Path) -> str:
    """The folder is readable as one run or refused: returns "old" / "new" (the results'
    message) or "refused".  Whenever results.h5 exists every run file beside it carries its
    run id, and a frames.xdmf always has its own frames.h5."""
    present = {n for n in sc.RUN_FILES if (d / n).is_file()}
    ids = {n: _run_id(d / n) for n in present if n != sc.FILES["plot"]}
    if sc.FILES["xdmf"] in present:  # what ParaView opens is never paired with another run's data
        assert sc.FILES["xdmf_data"] in present and ids[sc.FILES["xdmf"]] == ids[sc.FILES["xdmf_data"]], (d, ids)
    if sc.FILES["results"] not in present:
        with pytest.raises(FileNotFoundError, match="results file not found") as info:
            read_results(d / sc.FILES["results"])
        if any(atomic.is_temp_of(p.name, sc.FILES["results"]) for p in d.iterdir()):
            assert "an interrupted run left" in str(info.value) and "run it again" in str(info.value)
        return "refused"
    res = read_results(d / sc.FILES["results"])  # must not raise: the set is one run's
    rid = res["attrs"]["run_id"]
    assert all(v == rid for v in ids.values()), (d, rid, ids)
    if sc.FILES["plot"] in present and (d / sc.FILES["plot"]).stat().st_size < 16:  # the dummy plots say whose they are
        assert (d / sc.FILES["plot"]).read_text() == res["message"]
    return res["message"]


# ----------------------------------------------------------------------------------------
# RunFolder in-process
def test_run_folder_commit_order_orphans_and_stale_files(tmp_path):
    d = tmp_path / "run"
    old = write_run(d, tag="old", state=True)
    assert sorted(p.name for p in d.iterdir()) == sorted(sc.RUN_FILES) and _leftovers(d) == []
    # temporaries of killed runs (nested ones too) and files that are not the run's
    orphans = [".frames.tmp-0badc0de.h5", ".frames.tmp-0badc0de.xdmf", ".results.tmp-12345678.h5", ".state.tmp-1a2b3c4d.h5", "..plot.tmp-1a2b3c4d.tmp-5e6f7a8b.png", ".tissuejax-probe.tmp-00000000"]
    keep = [".other.tmp-12345678.h5", "notes.txt", ".results.h5.bak"]
    for n in orphans + keep:
        (d / n).write_bytes(b"x" * 100)
    phases = []
    f = RunFolder(d, sc.RUN_FILES, entry="results.h5", phase_hook=phases.append)
    assert sorted(p.name for p in f.orphans_removed) == sorted(orphans) and phases == ["prepared"]
    assert sorted(p.name for p in d.iterdir() if p.name not in sc.RUN_FILES) == sorted(keep)
    with f.stage("results.h5") as tmp:  # staged under a temporary name, nothing published yet
        output.write_results(tmp, times=[0.0], message="new", run_id=f.run_id, run_files={"frames": "frames.h5"})
    with output.XdmfSeriesWriter(d / "frames.xdmf", tm.beam((2, 1, 1)), run_id=f.run_id, opener=f.stage_path) as w:
        w.write(0.0, tm.beam((2, 1, 1)).nodes)
    assert read_results(d / "results.h5")["attrs"]["run_id"] == old and set(f.staged) == {"results.h5", "frames.h5", "frames.xdmf"}
    published = f.commit()
    assert list(published) == ["frames.h5", "frames.xdmf", "results.h5"]  # publish order, the entry last
    assert phases == [
        "prepared",
        "staged:results.h5",
        "staged:frames.h5",
        "staged:frames.xdmf",
        "staged",
        "removed:results.h5",
        "removed:state.h5",
        "removed:plot.png",
        "removed:frames.xdmf",
        "removed:frames.h5",
        "removed-old",
        "published:frames.h5",
        "published:frames.xdmf",
        "published:results.h5",
        "committed",
    ]
    # the stale state.h5 and plot.png of the interrupted old run are gone; the new set agrees
    assert sorted(p.name for p in d.iterdir()) == sorted(["frames.h5", "frames.xdmf", "results.h5"] + keep)
    res = read_results(d / "results.h5")
    assert res["message"] == "new" and _run_id(d / "frames.h5") == _run_id(d / "frames.xdmf") == f.run_id != old
    # a failing writer stages nothing, abort drops what was staged; the folder keeps the run
    g = RunFolder(d, sc.RUN_FILES)
    with pytest.raises(RuntimeError, match="boom"):
        with g.stage("state.h5") as tmp:
            tmp.write_bytes(b"partial")
            raise RuntimeError("boom")
    with g.stage("plot.png") as tmp:
        tmp.write_bytes(b"png")
    with g.stage("plot.png", required=False):
        pass  # a writer that writes nothing (no matplotlib): the earlier staged file stays
    with pytest.raises(FileNotFoundError, match="did not create"):
        with g.stage("results.h5"):
            pass
    assert list(g.staged) == ["plot.png"]
    g.abort()
    assert g.staged == {} and _leftovers(d) == [".other.tmp-12345678.h5"] and read_results(d / "results.h5")["message"] == "new"
    with pytest.raises(ValueError, match="relative path"):
        RunFolder(d, ["../escape.h5"])
    with pytest.raises(ValueError, match="not inside the run folder"):
        g.stage_path(tmp_path / "elsewhere.h5")


def test_read_results_refuses_files_of_different_runs(tmp_path):
    d = tmp_path / "run"
    write_run(d, tag="a", state=True)
    assert read_results(d / "results.h5")["message"] == "a"
    keep = tmp_path / "keep"
    shutil.copytree(d, keep)
    write_run(tmp_path / "other", tag="b", state=False)
    shutil.copy(tmp_path / "other" / "frames.h5", d / "frames.h5")  # frames of another run beside the results
    with pytest.raises(ResultsError, match=r"results\.h5 and .*frames\.h5 are of different runs .*interrupted or failed write.*run the scene again"):
        read_results(d / "results.h5")
    assert read_results(d / "results.h5", check_run=False)["message"] == "a"
    with h5py.File(d / "frames.h5", "r+") as h:  # frames without a run id (an old tissuejax wrote them)
        del h.attrs["run_id"]
    with pytest.raises(ResultsError, match="frames.h5 has no run id"):
        read_results(d / "results.h5")
    os.unlink(d / "frames.h5")
    (d / "frames.xdmf").write_text((tmp_path / "other" / "frames.xdmf").read_text())
    with pytest.raises(ResultsError, match=r"frames\.xdmf are of different runs"):  # the index names its run too
        read_results(d / "results.h5")
    os.unlink(d / "frames.xdmf")
    assert read_results(d / "results.h5")["message"] == "a"  # missing companions are allowed
    with h5py.File(keep / "state.h5", "r+") as h:
        h.attrs["run_id"] = "0" * 32
    with pytest.raises(ResultsError, match="state.h5 has run id 0000"):
        read_results(keep / "results.h5")


def test_truncated_files_are_results_errors(tmp_path):
    p = output.write_results(tmp_path / "r.h5", times=np.linspace(0, 1, 5000), outputs={"y": np.arange(5000.0)})
    s = output.save_state(tmp_path / "s.h5", t=0.0, x=np.zeros((4000, 3)), step=0, reason="x")
    for path, reader, what in ((p, read_results, "results"), (s, output.load_state, "state")):
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])  # an interrupted copy / a full disk
        with pytest.raises(ResultsError, match=rf"this {what} file cannot be read \(.*truncated.*\); it is truncated or corrupt"):
            reader(path)
    # a missing results file with a temporary beside it names the interrupted write
    (tmp_path / ".gone.tmp-1a2b3c4d.h5").write_bytes(b"")
    with pytest.raises(FileNotFoundError, match=r"results file not found: .*gone\.h5 \(an interrupted run left \.gone\.tmp-1a2b3c4d\.h5"):
        read_results(tmp_path / "gone.h5")


def test_check_output_paths_and_os_error_messages(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputError, match=r"output folder .*file is an existing file, not a folder: give a folder path \(--out DIR\)") as info:
        output.check_output_dir(f)
    assert info.value.errno == errno.ENOTDIR and isinstance(info.value, OSError)
    with pytest.raises(OutputError, match=r"cannot create the output folder .*file/sub: a part of the path is a file, not a folder \[ENOTDIR\]"):
        output.check_output_dir(f / "sub")
    with pytest.raises(OutputError, match=r"is a folder: give a file path") as info:
        output.check_output_file(tmp_path)
    assert info.value.errno == errno.EISDIR
    assert output.check_output_file(tmp_path / "new" / "out.h5") == tmp_path / "new" / "out.h5" and (tmp_path / "new").is_dir()
    assert _leftovers(tmp_path) == []  # the probe file is removed
    # one line: path, errno meaning, fix; HDF5's messages give their errno and file name
    assert atomic.describe_os_error(OSError(errno.EFBIG, "File too large"), path="out/frames.h5") == (
        "cannot write out/frames.h5: file too large (a file-size limit such as `ulimit -f`, or the file system's largest file) [EFBIG]; "
        "raise the limit (ulimit -f unlimited) or make the outputs smaller (output.every = N, output.positions = false, output.xdmf = false)"
    )
    h5 = OSError("Unable to synchronously write data (file write failed: time = Mon, filename = 'out/r.h5', file descriptor = 3, errno = 28, error message = 'No space left')")
    assert atomic.describe_os_error(h5).startswith("cannot write out/r.h5: no space left on the device [ENOSPC]; free disk space")
    assert atomic.describe_os_error(PermissionError(errno.EACCES, "Permission denied", "/x")) == (
        "cannot write /x: permission denied [EACCES]; choose a folder you can write (--out DIR) or change its permissions (chmod u+w)"
    )
    e = OutputError("msg", code=errno.ENOSPC, filename="p", saved={"state": "p/state.h5"})
    import pickle

    e2 = pickle.loads(pickle.dumps(e))
    assert str(e2) == "msg" and e2.errno == errno.ENOSPC and e2.saved == {"state": "p/state.h5"}


def test_cli_out_naming_a_file_or_an_unusable_folder_is_exit_5(tmp_path, capsys):
    f = tmp_path / "file.h5"
    f.write_text("x")
    cases = [
        (["run", "beam_sag", "--out", str(f)], "the output folder"),  # checked before the scene is built
        (["demo", "--out", str(f / "sub")], "a part of the path is a file"),
        (["batch", "slab_materials", "--out", str(tmp_path)], "sweep results file (--out)"),
        (["fit", "--out", str(f), "--no-progress"], "is an existing file, not a folder"),
        (["haptic", "thigh_exam", "--out", str(f)], "is an existing file, not a folder"),
    ]
    for argv, msg in cases:
        assert main(argv) == EXIT_FILESYSTEM, argv
        err = capsys.readouterr().err
        assert err.startswith("tissuejax: error: ") and msg in err and len(err.strip().splitlines()) == 1, (argv, err)
    assert f.read_text() == "x" and not (tmp_path / "slab_materials.h5").exists()


# ----------------------------------------------------------------------------------------
# SIGKILL at every commit phase (forked children of one driver; no solve)
_KILL_DRIVER = """
import json, os, shutil, signal, sys
from pathlib import Path
import test_run_folder as T

base, root, phases = Path(sys.argv[1]), Path(sys.argv[2]), json.loads(sys.argv[3])
for i, phase in enumerate(phases):
    d = root / f"p{i:02d}"
    shutil.copytree(base, d)
    pid = os.fork()
    if pid == 0:
        def hook(name, phase=phase):
            if name == phase:
                os.kill(os.getpid(), signal.SIGKILL)
        try:
            T.write_run(d, hook, tag="new", state=False, plot=False)
        finally:
            os._exit(3)  # only when the phase never came
    _, status = os.waitpid(pid, 0)
    print(json.dumps([phase, os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL]), flush=True)
"""


def test_sigkill_at_every_commit_phase_leaves_a_consistent_folder(tmp_path):
    base = tmp_path / "base"
    write_run(base, tag="old", state=True)  # an interrupted old run: frames, plot, state.h5, results.h5
    phases = []
    probe = tmp_path / "probe"
    shutil.copytree(base, probe)
    write_run(probe, phases.append, tag="new", state=False, plot=False)  # the phases of a new (completed) run
    assert "removed:state.h5" in phases and phases[-2:] == ["published:results.h5", "committed"]
    kill = phases[:-1]
    out = subprocess.run([sys.executable, "-c", _KILL_DRIVER, str(base), str(tmp_path), json.dumps(kill)], capture_output=True, text=True, env=_env(), timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    killed = [json.loads(line) for line in out.stdout.splitlines()]
    assert [k[0] for k in killed] == kill and all(k[1] for k in killed), killed
    seen = []
    for i, phase in enumerate(kill):
        d = tmp_path / f"p{i:02d}"
        got = assert_consistent(d)
        seen.append(got)
        if kill.index(phase) < kill.index("removed:results.h5"):
            assert got == "old" and (d / "state.h5").is_file()  # nothing touched yet: the whole old run
        elif phase == "published:results.h5":
            assert got == "new" and not (d / "state.h5").exists()
        else:
            assert got == "refused"
        # the next run into the folder cleans up: no orphans, no stale state, one run
        rid = write_run(d, tag="next", state=False, plot=False)
        assert _leftovers(d) == [] and not (d / "state.h5").exists() and not (d / "plot.png").exists(), (phase, os.listdir(d))
        assert assert_consistent(d) == "next" and _run_id(d / "frames.h5") == rid
    assert set(seen) == {"old", "refused", "new"}


# ----------------------------------------------------------------------------------------
# a real run, stopped at each phase (snapshots) and SIGKILLed mid-commit
_RUN_DRIVER = """
import os, signal, sys
from pathlib import Path
import tissuejax
from tissuejax import scene as sc
import test_run_folder as T

tissuejax.enable_x64()  # as the tissuejax command does (importing tissuejax changes no JAX setting)

out, log, kill = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
scene = sc.load_scene(T.BEAM, ["solver.load_steps=3"])

def interrupt(name):
    if name == "frame:2":
        raise KeyboardInterrupt

first = sc.run_scene(scene, out, progress=False, phase_hook=interrupt)  # the old run: interrupted, state.h5 saved
assert first["status"] == "interrupted" and (out / "state.h5").is_file(), first
fh = open(log, "a")

def hook(name):
    fh.write(name + "\\n")
    fh.flush()
    os.kill(os.getpid(), signal.SIGKILL if name == kill else signal.SIGSTOP)

sc.run_scene(scene, out, progress=False, phase_hook=hook)
"""


def test_real_run_killed_at_each_phase_then_rerun(tmp_path):
    out, log, snaps = tmp_path / "out", tmp_path / "phases.log", tmp_path / "snap"
    kill = "published:frames.xdmf"
    p = subprocess.Popen([sys.executable, "-c", _RUN_DRIVER, str(out), str(log), kill], env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    taken = []
    try:
        while True:
            _, status = os.waitpid(p.pid, os.WUNTRACED)  # returns when the child stops itself, or ends
            if not os.WIFSTOPPED(status):
                break
            phase = log.read_text().splitlines()[-1]
            shutil.copytree(out, snaps / f"{len(taken):02d}")  # the folder a SIGKILL at this phase leaves
            taken.append(phase)
            os.kill(p.pid, signal.SIGCONT)
    except BaseException:
        os.kill(p.pid, signal.SIGKILL)
        os.waitpid(p.pid, 0)
        raise
    p.returncode = -signal.SIGKILL  # reaped above
    err = p.stderr.read().decode()
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, err[-3000:]
    assert taken[:4] == ["prepared", "frame:1", "frame:2", "frame:3"] and "removed:state.h5" in taken and taken[-1] == "published:frames.h5", taken
    for k, phase in enumerate(taken):
        d = snaps / f"{k:02d}"
        got = assert_consistent(d)
        if taken.index(phase) < taken.index("removed:results.h5"):
            assert got == "interrupted by the user after 2 frames" and (d / "state.h5").is_file(), phase
        else:
            assert got == "refused", phase
        if phase.startswith("frame:"):
            assert any(n.startswith(".frames.tmp-") for n in _leftovers(d)), (phase, _leftovers(d))  # the frames stream to temporaries
    # killed after frames.h5 and frames.xdmf were published, before results.h5: refused, naming the interrupted write
    assert assert_consistent(out) == "refused" and (out / "frames.xdmf").is_file() and not (out / "state.h5").exists()
    assert any(atomic.is_temp_of(n, "results.h5") for n in os.listdir(out))
    summary = sc.run_scene(sc.load_scene(BEAM, ["solver.load_steps=3"]), out, progress=False)  # the next run
    assert summary["status"] == "completed" and _leftovers(out) == [] and not (out / "state.h5").exists()
    assert assert_consistent(out) == "completed 4 frames"


# ----------------------------------------------------------------------------------------
# signals
def test_sigterm_stops_a_run_like_sigint(tmp_path, monkeypatch, capsys):
    class Escaped(Exception):
        pass

    def fallback(signum, frame):  # reached only if `main` did not install its SIGTERM handler
        raise Escaped

    pending = []
    update = output.Progress.update

    def signalling_update(self, n=1, **postfix):
        update(self, n, **postfix)
        if pending:  # the signal arrives after the first load step
            os.kill(os.getpid(), pending.pop())

    monkeypatch.setattr(output.Progress, "update", signalling_update)
    prev = signal.signal(signal.SIGTERM, fallback)
    try:
        got = {}
        for name, sig in (("term", signal.SIGTERM), ("int", signal.SIGINT)):
            pending.append(sig)
            code = main(["run", "beam_sag", "--out", str(tmp_path / name), "--no-progress", "--set", "body.0.mesh.res=[4, 2, 2]", "--set", "solver.load_steps=3"])
            cap = capsys.readouterr()
            assert signal.getsignal(signal.SIGTERM) is fallback  # restored after the command
            res = read_results(tmp_path / name / "results.h5")
            state = output.load_state(tmp_path / name / "state.h5")
            got[name] = (code, "interrupted" in cap.out, res["status"], res["times"].tolist(), state["step"], sorted(os.listdir(tmp_path / name)))
            assert np.allclose(state["x"], res["positions"][-1])
    finally:
        signal.signal(signal.SIGTERM, prev)
    assert got["term"] == got["int"], got
    assert got["term"][:3] == (EXIT_INTERRUPTED, True, "interrupted") and got["term"][5] == sorted(sc.RUN_FILES)


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.5, 6.0], ids=["during-compile", "while-streaming"])
def test_kill_pid_on_tissuejax_run_writes_the_last_state(tmp_path, delay):
    """A real ``kill PID`` (SIGTERM) from outside ``tissuejax run``, ``delay`` seconds after its
    run folder opened: early, the signal usually lands while XLA compiles the first solve (the
    case that crashed in native code during interpreter shutdown, now skipped by
    ``cli.entry``); later, while the frames stream.  Either way: exit 130, no crash, an
    "interrupted" results.h5, the last good state, no temporaries."""
    out = tmp_path / "out"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tissuejax.cli",
            "run",
            "slab_indentation",
            "--out",
            str(out),
            "--no-progress",
            "--set",
            "body.0.mesh.n_xy=[6, 6]",
            "--set",
            "body.0.mesh.layers.0.cells=2",
            "--set",
            "solver.n_steps=2000",
        ],
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        import time

        t0 = time.monotonic()
        while not (out.is_dir() and any(n.startswith(".frames.tmp-") for n in os.listdir(out))) and time.monotonic() - t0 < 240:
            time.sleep(0.05)
        time.sleep(delay)
        p.terminate()
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == EXIT_INTERRUPTED, (p.returncode, stderr[-3000:])
    res = read_results(out / "results.h5")
    assert res["status"] == "interrupted" and res["times"].size < 2001
    assert output.load_state(out / "state.h5")["step"] >= 0
    assert _leftovers(out) == [] and "interrupted" in stdout


# ----------------------------------------------------------------------------------------
# file-system failures in a subprocess: a read-only folder, a file-size limit
_RO_DRIVER = """
import json, sys
from tissuejax.cli import main
codes = [main(["run", "beam_sag", "--out", p, "--no-progress"]) for p in sys.argv[1:]]
print(json.dumps(codes))
"""


def test_read_only_folder_is_exit_5_with_a_clear_message(tmp_path):
    ro = tmp_path / "ro"
    (ro / "existing").mkdir(parents=True)
    (ro / "existing" / "results.h5").write_bytes(b"old")
    os.chmod(ro / "existing", 0o555)
    os.chmod(ro, 0o555)
    cmd = [sys.executable, "-c", _RO_DRIVER, str(ro / "new"), str(ro / "existing")]
    if os.geteuid() == 0:  # root ignores the mode bits: run as an unprivileged user of a user namespace
        if shutil.which("unshare") is None or subprocess.run(["unshare", "--user", "--map-user=1000", "--map-group=1000", "true"]).returncode:
            pytest.skip("running as root and `unshare --user` is not available, so a read-only folder cannot be simulated")
        cmd = ["unshare", "--user", "--map-user=1000", "--map-group=1000"] + cmd
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=300)
    finally:
        os.chmod(ro, 0o755)
        os.chmod(ro / "existing", 0o755)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads(out.stdout.splitlines()[-1]) == [EXIT_FILESYSTEM, EXIT_FILESYSTEM]
    lines = [ln for ln in out.stderr.splitlines() if ln.startswith("tissuejax:")]
    assert lines == [
        f"tissuejax: error: cannot create the output folder {ro / 'new'}: permission denied [EACCES]; choose a folder you can write (--out DIR) or change its permissions (chmod u+w)",
        f"tissuejax: error: cannot write into the output folder {ro / 'existing'}: permission denied [EACCES]; choose a folder you can write (--out DIR) or change its permissions (chmod u+w)",
    ], out.stderr[-3000:]
    assert "Traceback" not in out.stderr and os.listdir(ro / "existing") == ["results.h5"]


def test_file_size_limit_stops_the_run_and_keeps_the_state(tmp_path):
    """``ulimit -f 100`` (100 KiB): the frames file of the small demo (~290 KiB) exceeds it after
    two frames; the run stops, the frames' temporaries are removed, ``state.h5`` and
    ``results.h5`` (status "failed") are still written, and the stale files of the old run go."""
    out = tmp_path / "out"
    write_run(out, tag="old", state=False)  # an old run in the folder: its frames must not survive beside the new results
    cmd = f"ulimit -f 100 && exec {sys.executable} -m tissuejax.cli demo --out {out} --no-progress"
    p = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, env=_env(), timeout=400)
    assert p.returncode == EXIT_FILESYSTEM, (p.stdout[-2000:], p.stderr[-3000:])
    last = p.stderr.strip().splitlines()[-1]
    assert last.startswith(f"tissuejax: error: the frames (frames.xdmf + frames.h5) could not be written: cannot write {out / 'frames.h5'}: file too large")
    assert "[EFBIG]; raise the limit (ulimit -f unlimited)" in last and f'saved in {out}: results.h5 (status "failed"' in last and "state.h5 (the last good state)" in last
    assert "slab_indentation: failed" in p.stdout and "Traceback" not in p.stderr
    res = read_results(out / "results.h5")
    state = output.load_state(out / "state.h5")
    assert res["status"] == "failed" and "the run stopped after" in res["message"] and "file too large" in res["message"]
    assert res["attrs"]["run_id"] == state["attrs"]["run_id"] and res["attrs"]["state_file"] == "state.h5" and "frames_file" not in res["attrs"]
    assert 1 <= res["times"].size < 11 and state["t"] == res["times"][-1] and np.isfinite(state["x"]).all()
    assert not (out / "frames.h5").exists() and not (out / "frames.xdmf").exists() and _leftovers(out) == []
