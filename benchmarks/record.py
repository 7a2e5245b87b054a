"""Run a benchmark and keep its whole output under ``benchmarks/results/<machine>/<name>.txt``.

    python benchmarks/record.py NAME -- python benchmarks/bench_vpt.py --vpt-repo "$VPT_REPO"

The file starts with the command (with ``--vpt-repo``'s value and any other path of this machine replaced by
a placeholder, in the output too), the date, the CPU as the kernel reports it (model, cores, vector units, whether it has
bfloat16 units: AMX or AVX512-BF16), the GPU where ``nvidia-smi`` names one, and the load average before and
after; then everything the benchmark printed. ``<machine>`` is derived from the same facts
(``xeon-2.00ghz-avx512-no-bf16-2vcpu``), so a run on another CPU or on a GPU adds a folder instead of
overwriting this one's numbers; a rerun on the same machine replaces ``NAME.txt`` (written atomically).
Run it on a quiet machine: nothing else running beside it (the header's load averages say whether it was).
"""

from __future__ import annotations

import datetime
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxadapter.utils import atomic_write_bytes  # noqa: E402


def cpu_facts() -> dict:
    """Model, logical CPUs and the vector / matrix flags that decide fp32 and bf16 speed (x86 ``/proc/cpuinfo``)."""
    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
    model = next(iter(re.findall(r"^model name\s*:\s*(.+)$", text, re.M)), os.uname().machine)
    flags = set(next(iter(re.findall(r"^flags\s*:\s*(.+)$", text, re.M)), "").split())
    return {
        "model": " ".join(model.split()),
        "cpus": os.cpu_count() or 1,
        "avx512": sorted(f.removeprefix("avx512") for f in flags if f.startswith("avx512")),
        "avx2": "avx2" in flags,
        "amx": sorted(f for f in flags if f.startswith("amx")),
        "bf16_units": "amx_bf16" in flags or "avx512_bf16" in flags,
        "hypervisor": "hypervisor" in flags,
    }


def gpu_name() -> str | None:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip().splitlines()[0] if out.returncode == 0 and out.stdout.strip() else None


def machine_name(cpu: dict, gpu: str | None) -> str:
    """A folder name from the facts: vendor/family word, clock, widest vector unit, bf16 units, CPU count."""
    model = cpu["model"].lower()
    word = next((w for w in ("xeon", "epyc", "ryzen", "core", "neoverse", "graviton") if w in model), "cpu")
    clock = re.search(r"(\d+(?:\.\d+)?)\s*ghz", model)
    vec = "avx512" if cpu["avx512"] else "avx2" if cpu["avx2"] else os.uname().machine
    parts = [word, *([f"{clock.group(1)}ghz"] if clock else []), vec,
             "amx" if cpu["amx"] else "bf16" if cpu["bf16_units"] else "no-bf16",
             f"{cpu['cpus']}{'vcpu' if cpu['hypervisor'] else 'cpu'}"]
    if gpu:
        parts.append(re.sub(r"[^a-z0-9]+", "-", gpu.lower()).strip("-"))
    return "-".join(parts)


def describe(cpu: dict, gpu: str | None) -> str:
    vec = f"AVX-512 ({'/'.join(cpu['avx512'])})" if cpu["avx512"] else "AVX2" if cpu["avx2"] else "no AVX2"
    bf16 = ("AMX (" + ", ".join(cpu["amx"]) + ")") if cpu["amx"] else \
        "AVX512-BF16, no AMX" if cpu["bf16_units"] else "no AMX, no AVX512-BF16"
    where = ", a virtual machine" if cpu["hypervisor"] else ""
    return f"{cpu['model']}, {cpu['cpus']} logical CPUs{where}; {vec}; {bf16}" + (f"; GPU {gpu}" if gpu else "; no GPU")


def _outside(word: str) -> bool:
    """Whether a command-line word is a path of this machine outside the repository (kept out of the results)."""
    return Path(word).is_absolute() and not str(Path(word).resolve()).startswith(str(ROOT))


def _placeholders(argv: list[str]) -> str:
    """The command as typed, with paths outside this repository replaced."""
    return " ".join("<path>" if _outside(w) else w for w in argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if len(argv) < 3 or argv[1] != "--" or not re.fullmatch(r"[\w.-]+", argv[0]):
        print("usage: python benchmarks/record.py NAME -- COMMAND ...  (NAME: letters, digits, . _ -)", file=sys.stderr)
        return 2
    name, command = argv[0], argv[2:]
    cpu, gpu = cpu_facts(), gpu_name()
    out_dir = ROOT / "benchmarks" / "results" / machine_name(cpu, gpu)
    before = "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    started = datetime.datetime.now(datetime.UTC)
    proc = subprocess.run(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    after = "{:.2f} {:.2f} {:.2f}".format(*os.getloadavg())
    seconds = (datetime.datetime.now(datetime.UTC) - started).total_seconds()
    header = [
        f"# {_placeholders(command)}",
        f"# {started:%Y-%m-%d %H:%M} UTC, {seconds:.0f} s, exit {proc.returncode}",
        f"# {describe(cpu, gpu)}",
        f"# load average (1, 5, 15 min) before: {before}; after: {after}",
        "",
    ]
    body = proc.stdout
    for w in filter(_outside, command):  # the output may echo a path given on the command line
        body = body.replace(w, "<path>")
    body = re.sub(re.escape(tempfile.gettempdir()) + r"/[^/\s]+", "<tmp>", body)  # a peer's code extracted there
    body = body.replace(str(ROOT), "<repo>")
    path = out_dir / f"{name}.txt"
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, ("\n".join(header) + "\n" + body).encode())
    sys.stdout.write(body)
    print(f"recorded: {path.relative_to(ROOT)}", file=sys.stderr)
    return proc.returncode


if __name__ == "__main__":
    raise SystemExit(main())
