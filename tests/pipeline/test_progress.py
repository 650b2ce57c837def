"""The one progress bar of the long commands."""

import io
import threading

from pipeline import progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_log_lines_at_each_tenth_and_the_end():
    out = io.StringIO()
    bar = progress.Progress(100, "work", stream=out)
    for i in range(100):
        bar.step(f"item {i}")
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 10, lines  # each tenth; the last is the end; close adds nothing
    assert lines[-1].startswith("work [" + "#" * progress.BAR_WIDTH + "] 100/100") and "item 99" in lines[-1]


def test_terminal_redraws_one_line_and_ends_it():
    out = _Tty()
    bar = progress.Progress(3, "synth", stream=out)
    for _ in range(3):
        bar.step()
    text = out.getvalue()
    assert text.count("\r") == 3 and text.endswith("\n") and text.count("\n") == 1


def test_close_before_the_end_and_disabled_bars():
    out = io.StringIO()
    bar = progress.Progress(10, "detect", stream=out)
    bar.step()
    bar.close("stopped")
    assert out.getvalue().splitlines()[-1].endswith("stopped")
    quiet = io.StringIO()
    off = progress.Progress(10, "x", enabled=False, stream=quiet)
    for _ in range(12):
        off.step()
    off.close()
    assert quiet.getvalue() == "" and off.done == 10


def test_steps_from_threads_are_all_counted():
    out = io.StringIO()
    bar = progress.Progress(800, "threads", stream=out)
    workers = [threading.Thread(target=lambda: [bar.step() for _ in range(100)]) for _ in range(8)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert bar.done == 800 and out.getvalue().splitlines()[-1].split("] ")[1].startswith("800/800")
