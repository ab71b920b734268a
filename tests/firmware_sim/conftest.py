"""Fixtures: a simulated board on a fake clock and its client; the same on a real pty."""

from __future__ import annotations

import pytest
from sim_client import Client, VirtualClient

from firmware_sim.api import BoardSpec
from firmware_sim.board import SimulatedBoard
from firmware_sim.virtual import VirtualBoard


@pytest.fixture
def board():
    """The board on a fake clock (:class:`VirtualBoard`): what it does, in board time."""
    b = VirtualBoard(BoardSpec(seed=11))
    b.start()
    yield b
    b.stop()


@pytest.fixture
def client(board):
    return VirtualClient(board)


@pytest.fixture
def pty_board():
    """The board on a real pty, for what only a pty shows (the link, termios, reopening)."""
    b = SimulatedBoard(BoardSpec(seed=11))
    b.start()
    yield b
    b.stop()
    assert "errors" not in b.stats, f"the board thread hit an error: {b.last_error}"


@pytest.fixture
def pty_client(pty_board):
    c = Client(pty_board.link)
    yield c
    c.close()
