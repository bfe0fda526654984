"""bmrl/interrupt.py through the command line's error handling: Ctrl-C stops a command once, with one
line and exit status 130, and no later press changes that."""

import signal

import pytest
import typer

import cli
from bmrl.interrupt import on_ctrl_c

INTERRUPTED = ("interrupted: finished phases and each training's last checkpoint are kept; the same command goes "
               "on from there")


@pytest.fixture
def terminal_sigint():
    """SIGINT as a terminal gives it (a suite started as a background job inherits it ignored)."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_after_a_ctrl_c_every_further_press_is_ignored_until_the_process_ends(terminal_sigint, capsys):
    with pytest.raises(typer.Exit) as exited, cli.one_line_errors():
        assert signal.getsignal(signal.SIGINT) is on_ctrl_c
        signal.raise_signal(signal.SIGINT)  # a real Ctrl-C, handled as it arrives
        pytest.fail("the press did not stop the command")
    assert exited.value.exit_code == 130
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN  # so also while the interpreter shuts down
    signal.raise_signal(signal.SIGINT)  # a second press: nothing happens
    assert capsys.readouterr().err.strip().splitlines() == [INTERRUPTED]
    signal.signal(signal.SIGINT, signal.default_int_handler)
    with cli.one_line_errors():  # a command with no Ctrl-C leaves the handler as it was
        assert signal.getsignal(signal.SIGINT) is on_ctrl_c
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


class PressedInAFinalizer:
    """A Ctrl-C that Python handles inside a finalizer, where it only prints an exception: the
    KeyboardInterrupt goes nowhere (seen in the suite: inside importlib's module-lock callback)."""

    def __del__(self):
        signal.raise_signal(signal.SIGINT)


def test_a_press_that_python_swallows_stops_the_command_at_its_next_progress_call(terminal_sigint, capsys):
    with pytest.raises(typer.Exit) as exited, cli.one_line_errors(), cli.progress_display() as progress:
        PressedInAFinalizer()  # made and finalized at once: the press is handled, and swallowed, in __del__
        progress.bar("training", 10)
        pytest.fail("the press was lost")
    assert exited.value.exit_code == 130
    assert capsys.readouterr().err.strip().splitlines() == [INTERRUPTED]  # nor the swallowed traceback


def test_a_press_swallowed_after_the_last_progress_call_still_ends_the_command_as_interrupted(terminal_sigint,
                                                                                                capsys):
    with pytest.raises(typer.Exit) as exited, cli.one_line_errors():
        PressedInAFinalizer()
    assert exited.value.exit_code == 130
    assert capsys.readouterr().err.strip().splitlines() == [INTERRUPTED]
