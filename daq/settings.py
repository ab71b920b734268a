"""Runtime settings, layered: command-line flags over environment variables
over the ``[armcal]`` table of a TOML file over built-in defaults.

Environment variables: ``ARMCAL_DB``, ``ARMCAL_SOCKET``, ``ARMCAL_PORT``,
``ARMCAL_BAUD``, ``ARMCAL_RATE_HZ``, ``ARMCAL_CONFIG`` (the TOML file itself).

The TOML file is ``--config FILE``, else ``$ARMCAL_CONFIG``, else the
station's system configuration :data:`SYSTEM_CONFIG`
(``/etc/armcal/armcal.toml``, written by ``contrib/install.sh``) when it
exists, so that every command on an installed station finds the daemon's
socket and database.  ``$ARMCAL_SYSTEM_CONFIG`` moves that path (tests,
packaging).
"""

from __future__ import annotations

import os
import pwd
from pathlib import Path
from typing import Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from armcal.errors import ConfigError, Remedy
from calibrate.artefact import ArtefactConfig
from calibrate.mpe import VerificationConfig
from calibrate.station import (
    Finite,
    StationConfig,
    WholeNumber,
    read_toml,
    station_from_mapping,
    validation_message,
)
from daq.numbers import parse_int

_T = TypeVar("_T", bound=BaseModel)


def default_data_dir() -> Path:
    """The user's data directory for armcal (XDG_DATA_HOME/armcal)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "armcal"


def default_runtime_dir() -> Path:
    """Where the daemon's socket lives by default (XDG_RUNTIME_DIR or /tmp)."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base:
        return Path(base) / "armcal"
    return Path("/tmp") / f"armcal-{os.getuid()}"


SYSTEM_CONFIG = Path("/etc/armcal/armcal.toml")
"""The station's configuration, read when neither --config nor $ARMCAL_CONFIG is given."""


def system_config_path() -> Path:
    """:data:`SYSTEM_CONFIG`, or ``$ARMCAL_SYSTEM_CONFIG`` when set."""
    return Path(os.environ.get("ARMCAL_SYSTEM_CONFIG") or SYSTEM_CONFIG)


def config_path_in_use(config_path: str | Path | None = None) -> Path | None:
    """The TOML file the settings come from: the flag, ``$ARMCAL_CONFIG``, the system one, or none."""
    given = config_path or os.environ.get("ARMCAL_CONFIG")
    if given:
        return Path(given)
    system = system_config_path()
    try:
        return system if system.is_file() else None
    except PermissionError:
        raise ConfigError(
            f"cannot read the station config {system}: permission denied (is this user in the armcal group?)",
            remedy=Remedy.CONFIG,
        ) from None


def default_operator() -> str | None:
    """The operator's name: ``$USER``, else the login name of this process's user."""
    name = os.environ.get("USER") or os.environ.get("LOGNAME")
    if name:
        return name
    try:
        return pwd.getpwuid(os.getuid()).pw_name
    except KeyError:
        return None


class NightlySettings(BaseModel):
    """The ``[nightly]`` table: how the nightly job puts a new calibration into service.

    ``promote``: ``auto`` makes a candidate active when the promotion rules
    say it is better; ``release`` stores, verifies and certifies it and leaves
    it for a person to release.  ``certificates_dir``: the folder under which
    each run writes its verification and certificate, in a folder of its own
    named by date (None: not written).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    promote: Literal["auto", "release"] = "auto"
    certificates_dir: Path | None = None


class Settings(BaseModel):
    """The settings every command may use."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    db: Path = Field(default_factory=lambda: default_data_dir() / "armcal.sqlite")
    socket: Path = Field(default_factory=lambda: default_runtime_dir() / "armcal.sock")
    port: str | None = None
    baud: Literal[115200, 230400, 460800, 1000000] = 115200  # the ENC3 board's rates
    rate_hz: WholeNumber = Field(100, ge=1, le=5555)  # 5555 frames/s: the most 1 Mbaud carries
    settle_s: Finite = Field(0.3, gt=0, le=10)
    settle_timeout_s: Finite = Field(10.0, gt=0, le=3600)
    # a joint whose counts spread over more than this inside the settle
    # window is still moving (1: a reading may flicker by one count)
    settle_tolerance_counts: WholeNumber = Field(1, ge=0, le=16)
    # the longest wait a client may ask for (settle_timeout_s of a capture): a longer one is
    # refused, so no client holds the capture lock for longer than this
    max_request_timeout_s: Finite = Field(60.0, gt=0, le=3600)
    # a client connection that sends nothing for this long (and does not follow the
    # reading stream) is closed by the daemon
    client_idle_timeout_s: Finite = Field(600.0, gt=0, le=86400)
    # a capture tag is refused when the tip, predicted from the reading, is
    # farther than this from the named hole (active calibration / nominal model)
    tag_tolerance_mm: Finite = Field(6.0, gt=0, le=100)
    tag_tolerance_nominal_mm: Finite = Field(15.0, gt=0, le=200)
    # ... or when another hole is nearer the predicted tip than the named one
    # by more than this (catches a neighbouring hole inside the nominal tolerance)
    tag_nearer_margin_mm: Finite = Field(3.0, ge=0, le=50)
    station: StationConfig = StationConfig()
    verification: VerificationConfig = VerificationConfig()  # the [verification] table: MPEs
    nightly: NightlySettings = NightlySettings()  # the [nightly] table
    artefacts: tuple[ArtefactConfig, ...] = ()  # the [[artefacts]] tables: calibrated lengths (docs/verification.md)
    # a reading older than this is stale: shown as such (measure, status, the capture toolbar),
    # never as the arm's position (the board streams rate_hz readings a second)
    reading_fresh_s: Finite = Field(0.5, gt=0, le=60)

    @model_validator(mode="after")
    def _timeouts_ordered(self) -> Settings:
        if self.settle_timeout_s > self.max_request_timeout_s:
            raise ValueError(f"settle_timeout_s {self.settle_timeout_s:g} is more than "
                             f"max_request_timeout_s {self.max_request_timeout_s:g}")
        return self


_ENV_INTEGERS = ("baud", "rate_hz")

_ENV = {
    "db": "ARMCAL_DB",
    "socket": "ARMCAL_SOCKET",
    "port": "ARMCAL_PORT",
    "baud": "ARMCAL_BAUD",
    "rate_hz": "ARMCAL_RATE_HZ",
}


def load_settings(config_path: str | Path | None = None, **flags: Any) -> Settings:
    """Resolve the settings.  ``flags`` whose value is None are not given."""
    config_path = config_path_in_use(config_path)
    values: dict[str, Any] = {}
    station: StationConfig = StationConfig()
    verification = VerificationConfig()
    nightly = NightlySettings()
    if config_path:
        data = read_toml(config_path)
        table = data.get("armcal", {})
        if not isinstance(table, dict):
            raise ConfigError(f"{config_path}: 'armcal' must be a table")
        values.update(table)
        station = station_from_mapping(data.get("station", {}), source=str(config_path))
        verification = _table_from(VerificationConfig, "verification", data.get("verification", {}), str(config_path))
        nightly = _table_from(NightlySettings, "nightly", data.get("nightly", {}), str(config_path))
        values["artefacts"] = _artefacts_from(data.get("artefacts", []), str(config_path))
    for key, var in _ENV.items():
        if os.environ.get(var):
            values[key] = os.environ[var]
            if key in _ENV_INTEGERS:
                try:
                    values[key] = parse_int(os.environ[var])
                except ValueError as err:
                    raise ConfigError(f"invalid environment variable {var}: {err}") from None
    values.update({k: v for k, v in flags.items() if v is not None})
    try:
        return Settings(**values, station=station, verification=verification, nightly=nightly)
    except ValidationError as err:
        loc, msg = validation_message(err, Settings)
        where = f"setting '{loc}'" if loc else "settings"
        raise ConfigError(f"invalid {where}: {msg}") from err


def _artefacts_from(tables: Any, source: str) -> tuple[ArtefactConfig, ...]:
    """The ``[[artefacts]]`` tables, one message naming a bad field or a repeated name."""
    if not isinstance(tables, list):
        raise ConfigError(f"{source}: 'artefacts' must be an array of tables ([[artefacts]])")
    out = tuple(_table_from(ArtefactConfig, f"artefacts[{k}]", t, source) for k, t in enumerate(tables))
    names = [a.name for a in out]
    for name in names:
        if names.count(name) > 1:
            raise ConfigError(f"{source}: two [[artefacts]] are named {name!r}")
    return out


def artefact_named(settings: Settings, name: str) -> ArtefactConfig:
    """The configured artefact called ``name``; ConfigError naming those configured."""
    for a in settings.artefacts:
        if a.name == name:
            return a
    known = ", ".join(a.name for a in settings.artefacts) or "none is configured ([[artefacts]])"
    raise ConfigError(f"no artefact {name!r}: {known}")


def _table_from(model: type[_T], name: str, table: Any, source: str) -> _T:
    """A top-level table (``[verification]``, ``[nightly]``), one message naming a bad field."""
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: '{name}' must be a table")
    try:
        return model.model_validate(table)
    except ValidationError as err:
        loc, msg = validation_message(err, model, (name,))
        raise ConfigError(f"{source}: invalid field '{loc}': {msg}") from err
