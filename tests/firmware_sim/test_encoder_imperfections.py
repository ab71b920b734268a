"""The simulated AS5040s' imperfections: INL harmonics, an off-centre magnet, flicker, the field's bits.

On the fake clock (:class:`VirtualBoard`): what the host receives, decoded by the host's own codec.
"""

from __future__ import annotations

import numpy as np
import pytest
from sim_client import VirtualClient

from calibrate.errors import InputError
from daq.cli.sim_encoders import parse_encoder_spec
from daq.enc3.codec import EncoderWord, Start, Stop
from firmware_sim.api import BoardSpec
from firmware_sim.arm import SimulatedArm
from firmware_sim.encoders import (
    ECCENTRICITY_DEG_PER_MM,
    PERFECT,
    EncoderImperfections,
    Harmonic,
    MagnetField,
    encoder_set,
    encoders_from_config,
)
from firmware_sim.virtual import VirtualBoard

RATE_HZ = 200


def _stream(encoders: tuple[EncoderImperfections, ...], seconds: float = 1.0, seed: int = 23) -> list[list[EncoderWord]]:
    """The decoded words of every SAMPLE streamed for ``seconds`` of board time, arm at rest."""
    with VirtualBoard(BoardSpec(seed=seed)) as board:
        board.set_encoders(encoders)
        client = VirtualClient(board)
        client.send(Start(RATE_HZ))
        client.quiet(seconds)
        client.send(Stop())
        return [[EncoderWord.decode(w) for w in s.words] for s in client.samples()]


def _sweep(encoder: EncoderImperfections, joint: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(exact positions, counts read) over a dense sweep of one joint, in counts."""
    board = VirtualBoard(BoardSpec(seed=5))
    arm = SimulatedArm(board.station, board.true_params)
    arm.set_encoders(tuple(encoder if j == joint else PERFECT for j in range(3)))
    perfect = SimulatedArm(board.station, board.true_params)
    exact, read = [], []
    for a in np.linspace(-170.0, 170.0, 601):
        angles = (a, 10.0, 90.0) if joint == 0 else (0.0, 10.0, a)
        pose = arm.set_joint_angles_deg(angles)
        exact.append(perfect.set_joint_angles_deg(angles).positions_counts[joint])
        read.append(pose.counts[joint])
    return np.array(exact), np.array(read)


def _first_harmonic_counts(exact: np.ndarray, read: np.ndarray) -> tuple[float, float]:
    """Amplitude (counts) and phase (deg) of the first harmonic of the error, count centres read."""
    err = (read + 0.5 - exact + 512) % 1024 - 512
    psi = np.radians(exact * 360.0 / 1024)
    design = np.column_stack([np.sin(psi), np.cos(psi), np.sin(2 * psi), np.cos(2 * psi), np.ones_like(psi)])
    coef, *_ = np.linalg.lstsq(design, err, rcond=None)
    return float(np.hypot(coef[0], coef[1])), float(np.degrees(np.arctan2(coef[1], coef[0])))


def test_the_inl_harmonic_is_read_with_its_amplitude_and_phase():
    enc = EncoderImperfections(harmonics=(Harmonic(order=1, amplitude_deg=0.5, phase_deg=30.0),))
    assert enc.error_deg(60.0) == pytest.approx(0.5)  # sin(60 + 30)
    exact, read = _sweep(enc)
    amplitude, phase = _first_harmonic_counts(exact, read)
    assert amplitude == pytest.approx(0.5 * 1024 / 360, abs=0.05)  # 1.42 counts, quantisation aside
    assert phase == pytest.approx(30.0, abs=3.0)
    # each count is the truncation of the position the chip reads, never another
    assert np.array_equal(read, np.floor(np.array([enc.position_read(x) for x in exact]) + 1e-9) % 1024)


def test_an_off_centre_magnet_is_a_first_harmonic_and_past_half_a_millimetre_raises_lin():
    enc = EncoderImperfections(eccentricity_mm=0.25, eccentricity_phase_deg=-45.0)
    amplitude, phase = _first_harmonic_counts(*_sweep(enc, joint=2))
    assert amplitude == pytest.approx(ECCENTRICITY_DEG_PER_MM * 0.25 * 1024 / 360, abs=0.05)
    assert phase == pytest.approx(-45.0, abs=3.0)
    last = _stream((enc, EncoderImperfections(eccentricity_mm=0.6), PERFECT), seconds=0.2)[-1]
    assert last[0].valid and not last[0].lin
    assert last[1].lin and last[1].invalid_reason == "lin"


def test_a_count_flickers_between_its_neighbours_at_rest():
    words = _stream((EncoderImperfections(flicker_fraction=0.3), PERFECT, PERFECT))
    counts = np.array([w[0].count for w in words])
    values, n = np.unique(counts, return_counts=True)
    assert len(words) >= RATE_HZ * 0.9 and len(values) == 2  # one count and one neighbour, nothing else
    assert abs(int(values[1]) - int(values[0])) == 1
    assert 0.2 < n.min() / n.sum() < 0.4  # 0.3 of 200 samples: the binomial's 4.5 sigma either side
    assert all(len({int(w[j].count) for w in words}) == 1 for j in (1, 2))  # the others hold still
    assert all(w[0].valid for w in words)


@pytest.mark.parametrize(("field", "inc", "dec", "reason"), [
    (MagnetField.WEAK, False, True, None),
    (MagnetField.STRONG, True, False, None),
    (MagnetField.OUT_OF_RANGE, True, True, "magnet_range"),
])
def test_the_field_out_of_range_sets_maginc_and_magdec(field, inc, dec, reason):
    words = _stream((PERFECT, EncoderImperfections(field=field), PERFECT), seconds=0.1)
    assert words and all((w[1].mag_inc, w[1].mag_dec, w[1].invalid_reason) == (inc, dec, reason) for w in words)
    assert all(w[0].invalid_reason is None and not w[0].magnet_warning for w in words)


def test_cof_and_lin_on_a_fraction_of_the_samples():
    words = _stream((PERFECT, PERFECT, EncoderImperfections(cof_fraction=0.5, lin_fraction=0.2)))
    cof = np.mean([w[2].cof for w in words])
    lin = np.mean([w[2].lin and not w[2].cof for w in words])  # LIN where COF does not already say invalid
    assert 0.35 < cof < 0.65 and 0.05 < lin < 0.25


def test_a_perfect_encoder_set_changes_nothing_on_the_wire():
    plain = _stream((PERFECT, PERFECT, PERFECT), seconds=0.2, seed=3)
    with VirtualBoard(BoardSpec(seed=3)) as board:
        client = VirtualClient(board)
        client.send(Start(RATE_HZ))
        client.quiet(0.2)
        client.send(Stop())
        untouched = [[EncoderWord.decode(w) for w in s.words] for s in client.samples()]
    assert plain == untouched


def test_flags_and_config_give_the_same_encoder_flags_over_the_file():
    joint, fields = parse_encoder_spec("1:h1=0.4@30,h2=0.1,flicker=0.2,eccentricity=0.1")
    assert joint == 1 and fields["flicker_fraction"] == 0.2 and fields["eccentricity_mm"] == 0.1
    config = encoders_from_config({"encoder1": {"flicker_fraction": 0.5, "field": "weak"},
                                   "encoder3": {"harmonics": [{"order": 2, "amplitude_deg": 0.3}]}}, "st.toml")
    one, two, three = encoder_set(config, {joint: fields})
    assert one.flicker_fraction == 0.2 and one.field is MagnetField.WEAK  # the flag over the file, the rest kept
    assert [(h.order, h.amplitude_deg, h.phase_deg) for h in one.harmonics] == [(1, 0.4, 30.0), (2, 0.1, 0.0)]
    assert two == PERFECT and three.harmonics[0].order == 2


@pytest.mark.parametrize(("spec", "words"), [
    ("4:field=weak", "JOINT 1, 2 or 3"),
    ("2field=weak", "JOINT 1, 2 or 3"),
    ("2:field=faint", "field"),
    ("2:flicker=1.5", "flicker_fraction"),
    ("2:h1=9@0", "amplitude_deg"),
    ("2:h1=0.1@x", "h1"),
    ("2:color=red", "color"),
    ("2:flicker", "not key=value"),
])
def test_a_bad_encoder_flag_is_one_clear_message(spec, words):
    with pytest.raises(InputError, match=words):
        parse_encoder_spec(spec)


def test_a_bad_config_table_is_one_clear_message():
    with pytest.raises(InputError, match=r"\[sim.encoder4\]"):
        encoders_from_config({"encoder4": {}}, "st.toml")
    with pytest.raises(InputError, match=r"st.toml: \[sim.encoder2\]: eccentricity_mm"):
        encoders_from_config({"encoder2": {"eccentricity_mm": -1}}, "st.toml")


def test_armcal_sim_reads_the_config_tables_and_the_flags_over_them(tmp_path):
    from daq.cli.sim_cmds import sim_encoders

    config = tmp_path / "station.toml"
    config.write_text('[sim.encoder2]\nfield = "weak"\nflicker_fraction = 0.1\n\n'
                      '[sim.encoder3]\nharmonics = [{order = 1, amplitude_deg = 0.5, phase_deg = 90}]\n')
    one, two, three = sim_encoders(str(config), ["2:flicker=0.4"])
    assert one == PERFECT and two.field is MagnetField.WEAK and two.flicker_fraction == 0.4
    assert three.harmonics == (Harmonic(order=1, amplitude_deg=0.5, phase_deg=90.0),)
    config.write_text('[sim.encoder2]\nfield = "loud"\n')
    with pytest.raises(InputError, match=r"station.toml: \[sim.encoder2\]: field"):
        sim_encoders(str(config), [])


def test_the_control_socket_sets_one_encoder_over_what_it_has():
    from firmware_sim.control import handle_request

    with VirtualBoard(BoardSpec(seed=2)) as board:
        joint, fields = parse_encoder_spec("2:field=weak")  # armcal sim-ctl encoder 2:field=weak
        reply = handle_request(board, {"cmd": "encoder", "joint": joint, "fields": fields})
        assert reply["ok"] and reply["encoders"][1]["field"] == "weak"
        reply = handle_request(board, {"cmd": "encoder", "joint": 2, "fields": {"flicker_fraction": 0.1}})
        assert board.encoders[1] == EncoderImperfections(field=MagnetField.WEAK, flicker_fraction=0.1)
        assert board.encoders[0] == board.encoders[2] == PERFECT
        assert handle_request(board, {"cmd": "status"})["encoders"][1]["flicker_fraction"] == 0.1
        bad = handle_request(board, {"cmd": "encoder", "joint": 4, "fields": {}})
        assert not bad["ok"] and "joint" in bad["error"]
        bad = handle_request(board, {"cmd": "encoder", "joint": 1, "fields": {"lin_fraction": 2}})
        assert not bad["ok"] and "lin_fraction" in bad["error"]
