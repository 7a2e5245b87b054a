"""Progress bars that tell the truth: no ETA from a step that compiled, no full bar for a failed episode."""

from __future__ import annotations

import io
import time
from types import SimpleNamespace

from tqdm import tqdm

from jaxadapter.data.extract import Tally
from jaxadapter.utils import compiled_yet, restart_clock


def test_the_clock_restarts_after_the_compiling_step():
    out = io.StringIO()
    bar = tqdm(total=100, file=out, mininterval=0, ascii=True)
    bar.set_postfix_str("compiling the train step", refresh=True)
    time.sleep(0.3)  # XLA compiling
    bar.update(10)
    before = bar.format_dict
    restart_clock(bar)
    after = bar.format_dict
    assert bar.n == 10 and before["elapsed"] >= 0.3 > after["elapsed"]
    assert "compiling" in out.getvalue() and "compiling" not in str(bar)
    bar.update(10)  # from here the rate is that of the steps, not of the compilation
    assert bar.format_dict["rate"] is None or bar.format_dict["rate"] > 10 / 0.3
    bar.close()


def test_compiled_yet():
    import jax

    f = jax.jit(lambda x: x + 1)
    assert not compiled_yet(f)
    f(1.0)
    assert compiled_yet(f) and compiled_yet(lambda x: x)


def test_a_failed_episode_is_not_counted_done(monkeypatch):
    failures = []
    plan = SimpleNamespace(pending=["a", "b"], rows={"a": 600, "b": 600},
                           cache=SimpleNamespace(record_failure=lambda name, msg: failures.append(name)))
    tally = Tally(plan, log=lambda m: None)
    tally.start_bar(True)
    a, b = SimpleNamespace(name="a"), SimpleNamespace(name="b")
    tally.encoded(a, 300)
    tally.fail(a, "frame 300: cannot decode")
    tally.encoded(b, 600)
    tally.finished(b, 600, 0, committed=True)
    assert tally.bar.n == 900 and tally.bar.total == 1200 and failures == ["a"]
    assert "1/2 episodes, 1 failed" in str(tally.bar)
    tally.close()
