"""Fixtures: a running simulated board and a plain pyserial client on its link."""

from __future__ import annotations

import pytest
from sim_client import Client

from firmware_sim.board import SimulatedBoard


@pytest.fixture
def board():
    b = SimulatedBoard(seed=11)
    b.start()
    yield b
    b.stop()
    assert "errors" not in b.stats, f"the board thread hit an error: {b.last_error}"


@pytest.fixture
def client(board):
    c = Client(board.link)
    yield c
    c.close()

