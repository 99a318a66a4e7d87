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


def test_the_last_line_is_drawn_once_however_often_it_is_reported():
    """An emulation reports its last step from the tick and again from run/end (whichever
    comes first): the line ends once, on a terminal or off it."""
    for out in (io.StringIO(), _Terminal()):
        line = ProgressLine(out)
        for n in (0, 2, 3, 3):
            line.show(n, 3, f"step {n}")
        assert out.getvalue().count("step 3") == 1 and out.getvalue().endswith("\n")


def test_work_that_ends_short_of_its_total_ends_the_line_there():
    """A run that stops early (it diverged, or was stopped) says where, and ends the line
    (what is printed next starts a line of its own), on a terminal or off it."""
    for out in (io.StringIO(), _Terminal()):
        line = ProgressLine(out)
        for n in (0, 41, 42):  # 41 and 42 are in the same tenth
            line.show(n, 100, f"step {n}")
        line.show(42, 100, "step 42", final=True)
        line.show(43, 100, "step 43")  # nothing after the end
        assert out.getvalue().rstrip("\n").endswith("step 42\x1b[K" if isinstance(out, _Terminal) else "step 42")
        assert out.getvalue().endswith("\n") and "step 43" not in out.getvalue()
