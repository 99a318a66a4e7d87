"""The one progress line every long command draws."""

import io

from coopcruise.tools.progress import ProgressLine


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_off_a_terminal_a_line_per_tenth_and_the_last():
    out = io.StringIO()
    line = ProgressLine(out)
    for n in range(101):
        line.show(n, 100, f"{n}/100")
    assert out.getvalue().splitlines() == [f"{n}/100" for n in range(0, 101, 10)]


def test_on_a_terminal_every_call_redraws_in_place_and_the_last_ends_the_line():
    out = _Terminal()
    line = ProgressLine(out)
    for n in range(4):
        line.show(n, 3, f"step {n}")
    text = out.getvalue()
    assert text.count("\r") == 4 and text.endswith("step 3\x1b[K\n") and text.count("\n") == 1
