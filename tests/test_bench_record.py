"""benchmarks/record.py: the machine's folder name and header from the CPU's facts, and a recorded run's file."""

import importlib.util
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _record():
    spec = importlib.util.spec_from_file_location("bench_record", ROOT / "benchmarks" / "record.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _facts(model, avx512=(), avx2=True, amx=(), bf16=False, cpus=2, vm=True):
    return {"model": model, "cpus": cpus, "avx512": sorted(avx512), "avx2": avx2, "amx": sorted(amx),
            "bf16_units": bf16, "hypervisor": vm}


def test_machine_names_tell_the_cpus_apart():
    r = _record()
    xeon = _facts("Intel(R) Xeon(R) Processor @ 2.00GHz", avx512=("f", "bw", "vl"))
    spr = _facts("Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz", avx512=("f", "bf16"), amx=("amx_bf16", "amx_tile"),
                 bf16=True)
    epyc = _facts("AMD EPYC 7B13 64-Core Processor", cpus=4)
    assert r.machine_name(xeon, None) == "xeon-2.00ghz-avx512-no-bf16-2vcpu"
    assert r.machine_name(spr, None) == "xeon-2.70ghz-avx512-amx-2vcpu"
    assert r.machine_name(epyc, None) == "epyc-avx2-no-bf16-4vcpu"
    assert r.machine_name(xeon, "NVIDIA H100 80GB HBM3") == "xeon-2.00ghz-avx512-no-bf16-2vcpu-nvidia-h100-80gb-hbm3"
    assert "no AMX, no AVX512-BF16" in r.describe(xeon, None) and "AMX (amx_bf16, amx_tile)" in r.describe(spr, None)
    this = r.cpu_facts()  # this machine's, read from the kernel
    assert this["cpus"] >= 1 and this["model"] and r.machine_name(this, None).endswith(("cpu", "vcpu"))


def test_a_recorded_run_keeps_the_output_under_a_header_without_this_machines_paths(tmp_path):
    r = _record()
    script = tmp_path / "fake_bench.py"
    script.write_text(f"import sys\nprint('rate 12.5 frames/s from', {str(tmp_path)!r})\nprint('err', file=sys.stderr)\n")
    name = "test-record-fake"
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "record.py"), name, "--", sys.executable, str(script)],
                         capture_output=True, text=True, timeout=120)
    path = ROOT / "benchmarks" / "results" / r.machine_name(r.cpu_facts(), r.gpu_name()) / f"{name}.txt"
    try:
        assert out.returncode == 0, out.stderr
        text = path.read_text()
    finally:
        path.unlink(missing_ok=True)
    lines = text.splitlines()
    assert lines[0].startswith("# ") and "<path>" in lines[0] and str(tmp_path) not in text
    assert "exit 0" in lines[1] and "logical CPUs" in lines[2] and "load average" in lines[3]
    assert "rate 12.5 frames/s from <tmp>/" in text and "err" in text
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "record.py"), "x"], capture_output=True, text=True)
    assert bad.returncode == 2 and "usage:" in bad.stderr
