"""Every command line run as a user runs it, in a subprocess: an expected error is one ``error:`` line and exit
2, never a traceback; Ctrl-C is one line and exit 130; a listing whose reader goes away (``| head``) ends
quietly; ``contractor check`` exits 1 on a bad folder after its summary; FFmpeg's own log stays quiet.

The subprocesses of one test start together (each imports jax, which is most of its time).
"""

from __future__ import annotations

import gc
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import pytest
from episodes import simple_lines, write_bad_variants, write_episode, write_unpaired

from jaxadapter import args, cli
from jaxadapter.backbones import siglip
from jaxadapter.backbones.checkpoints import save_converted
from jaxadapter.data import features
from jaxadapter.nn import PRECISIONS
from jaxadapter.training import adapters
from jaxadapter.training.config import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
TINY = siglip.SiglipVisionConfig(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                 image_size=32, patch_size=16)
GOOD = "good-0123456789ab-20220715-094908"


def _env(**extra) -> dict:
    """The environment a user has: our checkout importable, Python's stdout buffered (no PYTHONUNBUFFERED), and
    no OPENCV_FFMPEG_LOGLEVEL (this pytest process set it when it imported the reader)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONUNBUFFERED", "OPENCV_FFMPEG_LOGLEVEL")}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    env.update(extra)
    return env


def _start(argv: list[str], cwd: Path, env: dict | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *argv], cwd=cwd, env=env or _env(), stdout=kw.pop("stdout", subprocess.PIPE),
                            stderr=subprocess.PIPE, text=True, **kw)


def _finish(procs: dict[str, subprocess.Popen], timeout: float = 300) -> dict[str, tuple[int, str, str]]:
    out = {}
    for key, p in procs.items():
        o, e = p.communicate(timeout=timeout)
        out[key] = (p.returncode, o or "", e)
    return out


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    """Inputs in the real formats, good and bad, in one folder the commands run in."""
    w = tmp_path_factory.mktemp("cli")
    save_converted(w / "bb", "siglip", siglip.config_to_dict(TINY), siglip.init(jax.random.PRNGKey(0), TINY), source={})
    (w / "badcfg").mkdir()
    (w / "badcfg" / "config.json").write_text("{not json")
    (w / "badcfg" / "params.safetensors").write_bytes((w / "bb" / "params.safetensors").read_bytes())
    write_episode(w / "good", GOOD, simple_lines(8))
    write_bad_variants(w / "bad")
    write_unpaired(w / "bad")
    (w / "notjson.model").write_text("hello")
    (w / "bad.weights").write_bytes(b"\x80\x02garbage")
    (w / "hf").mkdir()
    (w / "hf" / "config.json").write_text("[1, 2")
    (w / "list.json").write_text("[1, 2, 3]")
    (w / "offline.json").write_text(json.dumps({"basedir": "http://127.0.0.1:9/", "relpaths": ["a/x.mp4"]}))
    relpaths = [f"find-cave/rec-{i:05d}-0123456789ab-20220715-094908.mp4" for i in range(3000)]
    (w / "big.json").write_text(json.dumps({"basedir": "https://example.invalid/data/", "relpaths": relpaths}))
    (w / "small.json").write_text(json.dumps({"basedir": "https://example.invalid/data/", "relpaths": relpaths[:3]}))
    (w / "afile").write_text("not a folder\n")
    return w


# (command line, what the one error line must say); every input is wrong in a way a user gets it wrong
BAD_INPUTS = {
    "convert": (["-m", "jaxadapter.convert", "vpt", "--model", "notjson.model", "--weights", "bad.weights", "--out", "o"],
                "notjson.model: not a readable .model pickle"),
    "convert_weights.py": ([str(ROOT / "convert_weights.py"), "siglip2", "--checkpoint", "hf", "--out", "o"],
                           "hf/config.json: not valid JSON"),
    "extract": (["-m", "jaxadapter.extract", "--backbone", "badcfg", "--data", "good", "--no-progress"],
                "badcfg/config.json: not a valid converted config"),
    "contractor urls": (["-m", "jaxadapter.contractor", "urls", "list.json"],
                        "list.json: an index must be an object with 'basedir' and 'relpaths'"),
    "contractor check": (["-m", "jaxadapter.contractor", "check", "nosuch"], "nosuch: no such directory"),
    "contractor download": (["-m", "jaxadapter.contractor", "download", "offline.json", "--out", "dl"],
                            "http://127.0.0.1:9/a/x.mp4: download failed"),
    "synthetic": (["-m", "jaxadapter.synthetic", "--out", "afile", "--episodes", "1", "--frames", "2"],
                  "afile: is a file; --out names the folder"),
    "synthetic (OSError)": (["-m", "jaxadapter.synthetic", "--out", "afile/sub", "--episodes", "1", "--frames", "2"],
                            "afile/sub: Not a directory"),
    "predict": (["-m", "jaxadapter.predict", "--run", "bb", "--video", f"good/{GOOD}.mp4"],
                "bb: not a training run folder"),
    "train.py": ([str(ROOT / "train.py"), "--data", "good", "--backbone", "badcfg", "--runs", "runs"],
                 "badcfg/config.json: not a valid converted config"),
}


@pytest.fixture(scope="module")
def bad_runs(work):
    return _finish({k: _start(argv, work) for k, (argv, _) in BAD_INPUTS.items()})


@pytest.mark.parametrize("command", sorted(BAD_INPUTS))
def test_an_expected_error_is_one_line_and_exit_2(command, bad_runs):
    rc, out, err = bad_runs[command]
    assert "Traceback" not in out + err
    assert err.splitlines() == [err.strip()] and err.startswith("error: "), err
    assert BAD_INPUTS[command][1] in err
    assert rc == 2


def test_ctrl_c_is_one_line_and_exit_130(tmp_path):
    out = tmp_path / "syn"
    # as a terminal's Ctrl-C finds it: a test run started in the background (`pytest &`) ignores SIGINT, and
    # its children inherit that unless the default is put back
    p = _start(["-m", "jaxadapter.synthetic", "--out", str(out), "--episodes", "50", "--frames", "1200", "--no-progress"],
               tmp_path, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 240
    while not (out / ".partial").is_dir():  # it is writing its first episode
        assert p.poll() is None and time.monotonic() < deadline, p.communicate()
        time.sleep(0.05)
    time.sleep(0.5)
    p.send_signal(signal.SIGINT)
    o, err = p.communicate(timeout=120)
    assert err == "interrupted; run the same command again to resume\n" and o == ""
    assert p.returncode == 130
    assert not list(out.glob(".partial/*"))  # the half-written episode is gone; a rerun writes it whole


def test_a_listing_cut_short_ends_quietly(work):
    """``... | head -1`` and ``... | true``: the reader reads a line or nothing and goes away."""
    cases = {
        ("urls", "big.json", "read a line"): ["-m", "jaxadapter.contractor", "urls", "big.json"],
        ("urls", "small.json", "read nothing"): ["-m", "jaxadapter.contractor", "urls", "small.json"],
        ("check", "bad", "read nothing"): ["-m", "jaxadapter.contractor", "check", "bad"],
    }
    procs = {k: _start(argv, work) for k, argv in cases.items()}
    for (_, _, how), p in procs.items():
        if how == "read a line":
            assert p.stdout.readline().startswith("https://example.invalid/data/find-cave/rec-00000-")
        p.stdout.close()
    for key, p in procs.items():
        err = p.stderr.read()
        assert p.wait(timeout=300) in (0, 1), (key, err)  # 1: check finished its summary before the pipe closed
        assert "Traceback" not in err and "BrokenPipe" not in err and "Exception ignored" not in err, (key, err)


def test_contractor_check_exits_1_on_a_bad_folder_after_its_summary(work):
    runs = _finish({
        "bad": _start(["-m", "jaxadapter.contractor", "check", "bad"], work),
        "good": _start(["-m", "jaxadapter.contractor", "check", "good"], work),
    })
    rc, out, err = runs["bad"]
    lines = out.splitlines()
    assert rc == 1 and err == ""
    assert lines[-1] == "8 episode(s): 0 readable, 8 unreadable; 2 file(s) without a pair; 0 lines, 0 kept"
    assert sum(x.startswith("problem: ") and "no lonely-" in x for x in lines) == 2
    assert sum(x.startswith("error: ") for x in lines) == 8
    rc, out, err = runs["good"]
    assert (rc, err) == (0, "")
    assert out.splitlines() == [f"{GOOD}: 1 segment(s), 8 lines, 8 kept (0 null)",
                                "1 episode(s): 1 readable, 0 unreadable; 0 file(s) without a pair; 8 lines, 8 kept"]


READ_BAD_VIDEOS = """
import sys
from pathlib import Path
from jaxadapter.data import contractor as C
from jaxadapter.predict import _video_frames
for mp4 in sys.argv[1:]:
    mp4 = Path(mp4)
    ep = C.EpisodeFiles(mp4.stem, ((mp4, mp4.with_suffix(".jsonl")),))
    try:
        print(sum(len(c) for c in C.iter_episode_frames(ep, (32, 32))), "frames")
    except C.EpisodeError as e:
        print(e)
    try:
        print(sum(len(c) for c in _video_frames(mp4, (32, 32))), "frames")
    except Exception as e:
        print(e)
"""


def test_ffmpeg_says_nothing_before_our_message(work, tmp_path):
    """A truncated mp4 (no moov box) and one with garbage over its middle ("header damaged", "ac-tex damaged")."""
    damaged = write_episode(tmp_path, GOOD, simple_lines(8)).segments[0][0]
    data = bytearray(damaged.read_bytes())
    mid = len(data) // 3
    data[mid : mid + 2000] = bytes((i * 7919 + 13) % 251 for i in range(2000))
    damaged.write_bytes(bytes(data))
    truncated = next((work / "bad" / "truncated_mp4").glob("*.mp4"))
    argv = ["-c", READ_BAD_VIDEOS, str(truncated), str(damaged)]
    runs = _finish({"ours": _start(argv, tmp_path), "ffmpeg's log on": _start(argv, tmp_path, _env(OPENCV_FFMPEG_LOGLEVEL="16"))})
    rc, out, err = runs["ours"]
    assert (rc, err) == (0, "")
    lines = out.splitlines()
    assert f"{truncated}: cannot open the video (truncated: its 'mdat' box at byte" in lines[0]
    assert f"{truncated}: cannot open the video (truncated: its 'mdat' box at byte" in lines[1]
    assert f"{damaged}: frame " in lines[2] and "cannot decode" in lines[2]
    assert lines[3].endswith(" frames") and int(lines[3].split()[0]) < 8
    # the same reads with FFmpeg's log left on print what we keep quiet (so the check above can fail)
    rc, out2, err = runs["ffmpeg's log on"]
    noise = out2 + err  # OpenCV's log callback writes to stdout
    assert rc == 0 and "moov atom not found" in noise and "damaged" in noise


# ------------------------------------------------------------------------ flags checked at parse time

# (command, flags, what argparse's one error line says): every value is refused before any work, naming its flag
BAD_FLAGS = [
    ("train.py", ["--rollouts", "-2"], "argument --rollouts: must be an integer >= 0, got '-2'"),
    ("train.py", ["--epochs", "-1"], "argument --epochs: must be an integer >= 1, got '-1'"),
    ("train.py", ["--batch", "0"], "argument --batch: must be an integer >= 1"),
    ("train.py", ["--window", "0"], "argument --window: must be an integer >= 2"),
    ("train.py", ["--window", "1"], "argument --window: must be an integer >= 2"),
    ("train.py", ["--stride", "0"], "argument --stride: must be an integer >= 1"),
    ("train.py", ["--lr=-1e-3"], "argument --lr: must be a number > 0"),
    ("train.py", ["--lr", "nan"], "argument --lr: must be a number > 0"),
    ("train.py", ["--seed", "-1"], "argument --seed: must be an integer >= 0"),
    ("train.py", ["--balance-power", "1.5"], "argument --balance-power: must be a number in [0, 1]"),
    ("train.py", ["--frame-slack", "-3"], "argument --frame-slack: must be an integer >= 0, got '-3'"),
    ("train.py", ["--epochs", "four"], "argument --epochs: must be an integer >= 1, got 'four'"),
    ("train.py", ["--precision", "fp16"], "argument --precision: invalid choice: 'fp16'"),
    ("train.py", ["--resume", "--overwrite"], "argument --overwrite: not allowed with argument --resume"),
    ("train.py", ["--data", "d"], "give both --data and --backbone"),
    ("train.py", ["--data", "d", "--backbone", "a", "--backbone", "b"], "several --backbone values need --compare"),
    ("train.py", ["--num-processes", "2", "--process-id", "2", "--coordinator", "h:1"], "need 0 <= I < N"),
    ("train.py", ["--coordinator", "nohost"], "argument --coordinator: expected HOST:PORT"),
    ("jaxadapter.extract", ["--backbone", "b", "--data", "d", "--shard", "2/2"], "argument --shard: need 0 <= i < n"),
    ("jaxadapter.extract", ["--backbone", "b", "--data", "d", "--chunk", "0"], "argument --chunk: must be an integer >= 1"),
    ("jaxadapter.extract", ["--backbone", "b", "--data", "d", "--frame-slack", "-1"], "argument --frame-slack: must be"),
    ("jaxadapter.extract", ["--backbone", "b", "--data", "d", "--num-processes", "0"], "argument --num-processes: must be"),
    ("jaxadapter.contractor", ["urls", "i.json", "--limit", "-1"], "argument --limit: must be an integer >= 0"),
    ("jaxadapter.contractor", ["check", "r", "--frame-slack", "-3"], "argument --frame-slack: must be an integer >= 0"),
    ("jaxadapter.synthetic", ["--out", "o", "--frames", "0"], "argument --frames: must be an integer >= 1"),
    ("jaxadapter.synthetic", ["--out", "o", "--episodes", "-1"], "argument --episodes: must be an integer >= 0"),
    ("jaxadapter.synthetic", ["--out", "o", "--segment-frames", "0"], "argument --segment-frames: must be"),
    ("jaxadapter.predict", ["--run", "r", "--video", "v", "--seed", "-2"], "argument --seed: must be an integer >= 0"),
    ("jaxadapter.rollout", ["--run", "r", "--episodes", "0"], "argument --episodes: must be an integer >= 1"),
    ("jaxadapter.rollout", ["--run", "r", "--temperature", "0"], "argument --temperature: must be a number > 0"),
    ("jaxadapter.rollout", ["--run", "r", "--seed", "-1"], "argument --seed: must be an integer >= 0"),
    ("jaxadapter.convert", ["vpt", "--model", "m"], "the following arguments are required: --weights, --out"),
    ("jaxadapter.label", ["--idm", "i", "--videos", "v", "--precision", "fp16"], "argument --precision: invalid choice"),
    ("jaxadapter.train_idm", ["--data", "d", "--out", "o", "--window", "0"], "argument --window: must be an integer >= 1"),
    ("jaxadapter.train_idm", ["--data", "d", "--out", "o", "--lr", "0"], "argument --lr: must be a number > 0"),
]
HELPS = ["train.py", "jaxadapter.extract", "jaxadapter.contractor", "jaxadapter.synthetic", "jaxadapter.predict",
         "jaxadapter.rollout", "jaxadapter.convert", "convert_weights.py", "jaxadapter.label", "jaxadapter.train_idm"]

# Every command as `python -m` / `python train.py` runs it, one after the other in one process (each exits in
# argparse), with stderr caught per command; at the end, whether anything imported jax.
PARSE_ALL = """
import contextlib, io, json, runpy, sys
cases, out = json.loads(sys.argv[1]), []
for command, flags in cases:
    sys.argv = [command, *flags]
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        try:
            if command.endswith(".py"):
                runpy.run_path(command, run_name="__main__")
            else:
                runpy.run_module(command, run_name="__main__", alter_sys=True)
            code = 0
        except SystemExit as e:
            code = e.code
    out.append([code, err.getvalue(), std.getvalue()])
print(json.dumps({"runs": out, "jax": "jax" in sys.modules, "torch": "torch" in sys.modules}))
"""


def _script(command: str) -> str:
    return str(ROOT / command) if command.endswith(".py") else command


@pytest.fixture(scope="module")
def parsed():
    cases = [[_script(c), f] for c, f, _ in BAD_FLAGS] + [[_script(c), ["--help"]] for c in HELPS]
    p = subprocess.run([sys.executable, "-c", PARSE_ALL, json.dumps(cases)], cwd=ROOT, env=_env(), capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_every_bad_flag_is_refused_at_parse_time_naming_it(parsed):
    for (command, flags, says), (code, err, out) in zip(BAD_FLAGS, parsed["runs"]):
        assert code == 2 and out == "", (command, flags, code, out)
        assert err.startswith("usage: ") and says in err.splitlines()[-1] and ": error: " in err, (command, flags, err)
        assert "Traceback" not in err
    assert not parsed["jax"] and not parsed["torch"]  # nothing heavy was imported: no work can have started


def test_help_answers_before_jax_is_imported(parsed):
    helps = parsed["runs"][len(BAD_FLAGS):]
    for command, (code, err, out) in zip(HELPS, helps):
        assert code == 0 and err == "" and out.startswith("usage: "), (command, code, err)
    texts = dict(zip(HELPS, (o for _, _, o in helps)))
    assert "usage: python -m jaxadapter.convert" in texts["jaxadapter.convert"]
    assert "usage: convert_weights.py" in texts["convert_weights.py"]
    assert "SigLIP2" in texts["convert_weights.py"] and "SigLIP 1" in texts["convert_weights.py"]
    # the training options name their defaults: the ones TrainConfig has
    cfg = TrainConfig(adapters.TransformerAdapterConfig(feature_dim=8))
    train_help = " ".join(texts["train.py"].split())
    for flag, value in (("--epochs", cfg.epochs), ("--batch", cfg.data.batch), ("--window", cfg.adapter.window),
                        ("--stride", cfg.data.stride), ("--lr", cfg.optim.lr), ("--seed", cfg.seed),
                        ("--balance-power", cfg.data.balance_power)):
        m = re.search(rf"{flag} [A-Z_]+ ((?:(?! --).)*?)\(default ([0-9.e-]+)\)", train_help)
        assert m and float(m.group(2)) == value, (flag, value, m and m.group(0))
    assert not parsed["jax"]


def test_the_idm_trainers_defaults_are_its_configs():
    from jaxadapter import train_idm
    from jaxadapter.training.idm import IDMTrainConfig

    args, d = train_idm.parser().parse_args(["--data", "d", "--out", "o"]), IDMTrainConfig()
    assert [getattr(args, k) for k in ("epochs", "window", "stride", "batch", "seed", "lr")] == \
        [d.epochs, d.window, d.stride, d.batch, d.seed, d.lr]


def test_the_parsers_choices_are_the_librarys():
    assert args.PRECISIONS == tuple(PRECISIONS) and args.FEATURE_DTYPES == tuple(features.FEATURE_DTYPES)


# ------------------------------------------------------------------------------- Ctrl-C at start-up

def _loaded(pid: int, name: str) -> bool:
    """Whether process ``pid`` has mapped a shared library whose path holds ``name`` (it is importing it)."""
    try:
        return name in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").is_file(), reason="needs /proc to see how far start-up has come")
def test_ctrl_c_during_start_up_is_one_line_and_exit_130(work, tmp_path):
    """SIGINT at several moments of start-up: while numpy loads, while jaxlib loads (`import jax`), and 0.3, 1 and
    2 s later (the rest of the imports, XLA's start, the first work): never a traceback, never "Exception
    ignored", never carrying on to exit 0. (The first ~0.1 s, Python's own start before our first line, is
    Python's.)"""
    moments = (("numpy", 0.0), ("jaxlib", 0.0), ("jaxlib", 0.3), ("jaxlib", 1.0), ("jaxlib", 2.0))
    for i in range(2):  # alone, the extraction runs ~15 s: each is still working at the last moment
        write_episode(tmp_path / "data", f"ep{i}-0123456789ab-20220715-094908", simple_lines(100))
    procs = {}
    for k, moment in enumerate(moments):  # the extraction command: it imports jax at start-up
        argv = ["-m", "jaxadapter.extract", "--backbone", str(work / "bb"), "--data", str(tmp_path / "data"),
                "--out", str(tmp_path / f"cache{k}"), "--no-progress"]
        procs[moment] = _start(argv, tmp_path, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    due: dict = {}  # moment -> when to send, once it has come
    sent: set = set()
    deadline = time.monotonic() + 120
    while len(sent) < len(moments):
        for moment, p in procs.items():
            if moment not in due and _loaded(p.pid, moment[0]):
                due[moment] = time.monotonic() + moment[1]
            if moment in due and moment not in sent and time.monotonic() >= due[moment]:
                p.send_signal(signal.SIGINT)
                sent.add(moment)
            assert moment in sent or p.poll() is None, (moment, p.communicate())
        assert time.monotonic() < deadline
        time.sleep(0.005)
    for moment, p in procs.items():
        o, err = p.communicate(timeout=120)
        assert p.returncode == 130, (moment, p.returncode, err)
        assert len(err.splitlines()) == 1 and err.startswith("interrupted; "), (moment, err)
        assert "Traceback" not in o and "Exception" not in o, (moment, o)


def test_ctrl_c_inside_a_gc_callback_is_not_lost():
    """Python drops an exception raised in a gc callback ("Exception ignored in: <function _xla_gc_callback>");
    the command's handler raises it again once the callback has returned."""
    fired = []

    def callback(phase, info):  # registered, as jax's is, while the signal comes
        if phase == "start" and not fired:
            fired.append(1)
            signal.raise_signal(signal.SIGINT)

    def work():
        gc.callbacks.append(callback)
        try:
            gc.collect()
            for _ in range(500):  # the interrupt comes back within 0.05 s
                time.sleep(0.01)
        finally:
            gc.callbacks.remove(callback)
        return 0

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        t0 = time.monotonic()
        assert cli.run(work) == 130 and time.monotonic() - t0 < 2
    finally:
        signal.signal(signal.SIGINT, previous)



def _interrupt_while_compiling(argv: list[str], cwd: Path, delay_s: float) -> tuple[int, list[str]]:
    """Run ``argv`` with JAX's compile log on and send SIGINT ``delay_s`` after the encoder's XLA compilation
    began; return the exit code and stderr less the compile log."""
    p = _start(argv, cwd, env=_env(JAX_LOG_COMPILES="1", PYTHONUNBUFFERED="1"), stdout=subprocess.DEVNULL,
               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    err = []
    for line in p.stderr:  # XLA's compilation of the encoder starts right after this line
        err.append(line)
        if line.startswith("Finished jaxpr to MLIR module conversion jit(_encode"):
            break
    time.sleep(delay_s)
    p.send_signal(signal.SIGINT)
    err += p.stderr.readlines()
    return p.wait(timeout=120), [x for x in err if not x.startswith(("Finished ", "Compiling "))]


def test_ctrl_c_while_xla_compiles_is_one_line_and_exit_130(work, tmp_path):
    """Ctrl-C while XLA compiles the encoder: the command must not go through the interpreter's shutdown,
    where the garbage collector frees JAX's client under a compilation still running on XLA's threads (a
    segmentation fault, exit 139: 5 of 6 such interrupts before the command ended with os._exit)."""
    from concurrent.futures import ThreadPoolExecutor

    write_episode(tmp_path / "data", "ep0-0123456789ab-20220715-094908", simple_lines(100))
    # the compilation takes 0.2-2 s here: 4 interrupts spread over its first 0.27 s (each of them crashed with
    # 5 in 6 odds before the fix: 4 clean exits are the fix with odds of 1 in 1300 for a regression)
    delays = [0.09 * k for k in range(4)]
    argvs = [["-m", "jaxadapter.extract", "--backbone", str(work / "bb"), "--data", str(tmp_path / "data"),
              "--out", str(tmp_path / f"cache{k}"), "--no-progress"] for k in range(len(delays))]
    with ThreadPoolExecutor(2) as pool:  # two at a time: one compiles while the other starts up
        results = list(pool.map(lambda a, d: _interrupt_while_compiling(a, tmp_path, d), argvs, delays))
    for d, (rc, err) in zip(delays, results):
        assert (rc, len(err)) == (130, 1) and err[0].startswith("interrupted; "), (d, rc, err)
