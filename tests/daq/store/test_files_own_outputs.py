"""A writer replaces only a file armcal wrote for that purpose, and writes only in a folder of a trusted user."""

from __future__ import annotations

import os

import pytest

from calibrate.errors import InputError
from daq.cli import main
from daq.store.files import write_atomic
from daq.store.record import CalibrationRecord, FitRecord
from daq.store.storage import open_store
from daq.store.tables import FittedValues

CONFIG = '[armcal]\ndb = "station.sqlite"\nport = "/dev/serial/by-id/usb-ENC3-if00"\n'


@pytest.fixture
def station(tmp_path):
    db = tmp_path / "station.sqlite"
    with open_store(db) as store:
        store.calibrations.add(CalibrationRecord(fit=FitRecord(method="lm")), FittedValues([0.0] * 15, [],
            method="lm", param_set="full"), activate=True)
    config = tmp_path / "armcal.toml"
    config.write_text(CONFIG)
    return db, config


def _export(db, out, capsys, *extra) -> tuple[int, str]:
    code = main(["export", "--db", str(db), "--out", str(out), *extra])
    return code, capsys.readouterr().err


def test_an_export_replaces_an_earlier_export_and_nothing_else(station, tmp_path, capsys):
    db, config = station
    lock = tmp_path / "armcal.sock.lock"
    lock.write_bytes(b"")  # the daemon's lock file: empty
    page = tmp_path / "index.html"
    page.write_text("<!DOCTYPE html>\n<html><body>a page of the lab's own</body></html>\n")
    for victim in (config, lock, page):
        before = victim.read_bytes()
        code, err = _export(db, victim, capsys)
        assert code == 2 and err.count("\n") == 1, err
        assert f"refusing to replace {victim}: armcal did not write it as a calibration export" in err
        assert victim.read_bytes() == before
    out = tmp_path / "calibration.json"
    assert _export(db, out, capsys)[0] == 0
    assert _export(db, out, capsys)[0] == 0  # its own earlier export: replaced
    csv_out = tmp_path / "calibration.csv"
    assert _export(db, csv_out, capsys, "--format", "csv")[0] == 0
    assert _export(db, csv_out, capsys, "--format", "csv")[0] == 0
    code, err = _export(db, csv_out, capsys)  # a CSV export is not a JSON one
    assert code == 2 and "did not write it as a calibration export (JSON)" in err


def test_the_web_consoles_url_file_never_takes_the_place_of_another_file(station, tmp_path):
    from daq.settings import Settings
    from daq.web.server import remove_url, write_url

    db, config = station
    settings = Settings(db=db)
    with pytest.raises(InputError, match=r"refusing to replace .*armcal.toml: armcal did not write it as"):
        write_url(config, "http://127.0.0.1:8765/?token=abc", settings)
    assert config.read_text() == CONFIG
    url_file = tmp_path / "web.url"
    write_url(url_file, "http://127.0.0.1:8765/?token=abc", settings)
    write_url(url_file, "http://127.0.0.1:8766/?token=def", settings)  # its own: replaced
    os.replace(config, url_file)  # the config moved where the URL file was, while the console ran
    remove_url(url_file)
    assert url_file.read_text() == CONFIG  # not deleted: it is not the URL file any more
    write_url(tmp_path / "again.url", "http://127.0.0.1:8765/?token=abc", settings)
    remove_url(tmp_path / "again.url")
    assert not (tmp_path / "again.url").exists()


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a folder to another uid needs root (CI runs as root)")
def test_nothing_is_written_in_a_folder_another_user_owns(tmp_path):
    theirs = tmp_path / "theirs"
    theirs.mkdir()
    theirs.chmod(0o755)
    os.chown(theirs, 65534, 65534)
    with pytest.raises(InputError, match=r"its folder .*theirs belongs to uid 65534"):
        write_atomic(theirs / "export.json", "{}\n")
    assert list(theirs.iterdir()) == []
