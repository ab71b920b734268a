"""The database schema's versions: the sqlite-utils migrations.

:data:`migrations` is the ``"armcal"`` migration set applied by
:func:`daq.store.storage.open_store`.  A new version of the schema is a new
migration function appended here, never an edit of an applied one; the rows
it stores are the models of :mod:`daq.store.schema`.
"""

from __future__ import annotations

from sqlite_utils import Database
from sqlite_utils.migrations import Migrations

migrations = Migrations("armcal")


# --------------------------------------------------------------- migrations


@migrations()
def m001_initial(db: Database) -> None:
    """Sessions, poses, calibrations and the activation history."""
    db.execute(
        """CREATE TABLE sessions (
            id INTEGER PRIMARY KEY,
            operator TEXT,
            started_utc TEXT NOT NULL,
            ended_utc TEXT,
            board_serial TEXT,
            firmware TEXT,
            station_json TEXT,
            source TEXT NOT NULL CHECK (source IN ('capture', 'import'))
        )"""
    )
    db.execute(
        """CREATE TABLE poses (
            id INTEGER PRIMARY KEY,
            session_id INTEGER REFERENCES sessions(id),
            hole TEXT,
            height_mm REAL,
            x_m REAL NOT NULL,
            y_m REAL NOT NULL,
            z_m REAL NOT NULL,
            elbow TEXT CHECK (elbow IS NULL OR elbow IN ('up', 'down')),
            count1 INTEGER NOT NULL CHECK (count1 >= 0),
            count2 INTEGER NOT NULL CHECK (count2 >= 0),
            count3 INTEGER NOT NULL CHECK (count3 >= 0),
            word1 INTEGER, word2 INTEGER, word3 INTEGER,
            angle1_deg REAL, angle2_deg REAL, angle3_deg REAL,
            status TEXT,
            t_us INTEGER,
            host_utc TEXT,
            host_monotonic_s REAL,
            window_n INTEGER,
            window_spread_counts INTEGER,
            forced INTEGER NOT NULL DEFAULT 0,
            note TEXT,
            excluded INTEGER NOT NULL DEFAULT 0,
            excluded_reason TEXT,
            excluded_utc TEXT,
            created_utc TEXT NOT NULL
        )"""
    )
    db.execute("CREATE INDEX idx_poses_session ON poses(session_id)")
    db.execute(
        """CREATE TRIGGER poses_never_deleted BEFORE DELETE ON poses
           BEGIN SELECT RAISE(ABORT, 'poses are never deleted; exclude them instead'); END"""
    )
    db.execute(
        """CREATE TABLE calibrations (
            id INTEGER PRIMARY KEY,
            created_utc TEXT NOT NULL,
            method TEXT NOT NULL,
            param_set TEXT NOT NULL,
            seed INTEGER,
            values_json TEXT NOT NULL,
            report_json TEXT NOT NULL,
            pose_ids_json TEXT NOT NULL,
            n_poses INTEGER NOT NULL,
            holdout_sum_rms_m REAL,
            sum_rms_estimated_m REAL,
            active INTEGER NOT NULL DEFAULT 0 CHECK (active IN (0, 1)),
            promoted INTEGER NOT NULL DEFAULT 0,
            promoted_reason TEXT,
            activated_utc TEXT,
            station_json TEXT
        )"""
    )
    db.execute("CREATE UNIQUE INDEX idx_calibrations_one_active ON calibrations(active) WHERE active = 1")
    db.execute(
        """CREATE TABLE activations (
            id INTEGER PRIMARY KEY,
            calibration_id INTEGER NOT NULL REFERENCES calibrations(id),
            activated_utc TEXT NOT NULL,
            reason TEXT
        )"""
    )


@migrations()
def m002_import_source(db: Database) -> None:
    """Remember which file an import came from, so the same file is not imported twice."""
    db.execute("ALTER TABLE sessions ADD COLUMN source_file TEXT")
    db.execute("ALTER TABLE sessions ADD COLUMN source_sha256 TEXT")
    db.execute("CREATE INDEX idx_sessions_source_sha256 ON sessions(source_sha256)")


@migrations()
def m003_verification(db: Database) -> None:
    """A pose's purpose (calibration or verification; every earlier pose is a calibration
    pose) and the verification results."""
    db.execute(
        "ALTER TABLE poses ADD COLUMN purpose TEXT NOT NULL DEFAULT 'calibration'"
        " CHECK (purpose IN ('calibration', 'verification'))"
    )
    db.execute("CREATE INDEX idx_poses_purpose ON poses(purpose)")
    db.execute(
        """CREATE TABLE verifications (
            id INTEGER PRIMARY KEY,
            created_utc TEXT NOT NULL,
            calibration_id INTEGER REFERENCES calibrations(id),
            source TEXT NOT NULL,
            n_points INTEGER NOT NULL,
            e_max_mm REAL,
            l_max_mm REAL,
            passed INTEGER NOT NULL CHECK (passed IN (0, 1)),
            result_json TEXT NOT NULL
        )"""
    )
    db.execute("CREATE INDEX idx_verifications_calibration ON verifications(calibration_id)")


@migrations()
def m004_station_owner(db: Database) -> None:
    """Who is who at the station: the login that started each session (from the socket's peer
    credentials), the board the station's poses come from, and the indexes that keep a
    capture's checks independent of how many poses the station holds."""
    db.execute("ALTER TABLE sessions ADD COLUMN login TEXT")
    db.execute(
        """CREATE TABLE station_board (
            id INTEGER PRIMARY KEY CHECK (id = 1),
            board_serial TEXT NOT NULL,
            first_utc TEXT NOT NULL
        )"""
    )
    db.execute("CREATE INDEX IF NOT EXISTS idx_poses_location ON poses(hole, height_mm, elbow)")
    # how many poses of each purpose are (not) excluded, kept by triggers: a count costs the
    # same at a million poses as at ten (poses are never deleted)
    db.execute(
        """CREATE TABLE pose_counts (
            purpose TEXT NOT NULL,
            excluded INTEGER NOT NULL,
            n INTEGER NOT NULL,
            PRIMARY KEY (purpose, excluded)
        )"""
    )
    db.execute("INSERT INTO pose_counts (purpose, excluded, n) "
               "SELECT purpose, excluded, count(*) FROM poses GROUP BY purpose, excluded")
    db.execute(
        """CREATE TRIGGER pose_counts_insert AFTER INSERT ON poses BEGIN
             INSERT INTO pose_counts (purpose, excluded, n) VALUES (NEW.purpose, NEW.excluded, 1)
               ON CONFLICT (purpose, excluded) DO UPDATE SET n = n + 1;
           END"""
    )
    db.execute(
        """CREATE TRIGGER pose_counts_update AFTER UPDATE OF purpose, excluded ON poses
           WHEN OLD.purpose IS NOT NEW.purpose OR OLD.excluded IS NOT NEW.excluded BEGIN
             UPDATE pose_counts SET n = n - 1 WHERE purpose = OLD.purpose AND excluded = OLD.excluded;
             INSERT INTO pose_counts (purpose, excluded, n) VALUES (NEW.purpose, NEW.excluded, 1)
               ON CONFLICT (purpose, excluded) DO UPDATE SET n = n + 1;
           END"""
    )
    # the distinct locations (target and elbow) of the non-excluded poses, likewise: how many
    # poses stand at each, and how many locations each purpose has
    key = ("CAST(round({p}.x_m * 1e6) AS INTEGER) || ',' || CAST(round({p}.y_m * 1e6) AS INTEGER) || ',' "
           "|| CAST(round({p}.z_m * 1e6) AS INTEGER) || ',' || coalesce({p}.elbow, '')")
    new, old = key.format(p="NEW"), key.format(p="OLD")
    db.execute(
        """CREATE TABLE pose_locations (
            purpose TEXT NOT NULL,
            location TEXT NOT NULL,
            n INTEGER NOT NULL,
            PRIMARY KEY (purpose, location)
        )"""
    )
    db.execute("CREATE TABLE location_counts (purpose TEXT PRIMARY KEY, n INTEGER NOT NULL)")
    db.execute(f"INSERT INTO pose_locations (purpose, location, n) SELECT purpose, {key.format(p='poses')}, "
               "count(*) FROM poses WHERE excluded = 0 GROUP BY 1, 2")
    db.execute("INSERT INTO location_counts (purpose, n) SELECT purpose, count(*) FROM pose_locations GROUP BY 1")
    arrive = f"""
             INSERT INTO pose_locations (purpose, location, n) SELECT NEW.purpose, {new}, 1 WHERE NEW.excluded = 0
               ON CONFLICT (purpose, location) DO UPDATE SET n = n + 1;
             INSERT INTO location_counts (purpose, n) SELECT NEW.purpose, 1 WHERE NEW.excluded = 0 AND
               (SELECT n FROM pose_locations WHERE purpose = NEW.purpose AND location = {new}) = 1
               ON CONFLICT (purpose) DO UPDATE SET n = n + 1;"""
    leave = f"""
             UPDATE pose_locations SET n = n - 1 WHERE OLD.excluded = 0 AND purpose = OLD.purpose
               AND location = {old};
             UPDATE location_counts SET n = n - 1 WHERE OLD.excluded = 0 AND purpose = OLD.purpose AND
               (SELECT n FROM pose_locations WHERE purpose = OLD.purpose AND location = {old}) = 0;"""
    db.execute(f"CREATE TRIGGER pose_locations_insert AFTER INSERT ON poses BEGIN {arrive} END")
    db.execute(
        f"""CREATE TRIGGER pose_locations_update AFTER UPDATE OF purpose, excluded, x_m, y_m, z_m, elbow ON poses
           BEGIN {leave} {arrive} END"""
    )


@migrations()
def m005_pose_noise(db: Database) -> None:
    """Each pose's count spread and standard deviation per joint while the arm settled (the noise
    the fit is weighted with), and the probe each session was taken with (a fit never mixes probes)."""
    for j in (1, 2, 3):
        db.execute(f"ALTER TABLE poses ADD COLUMN spread{j}_counts INTEGER CHECK (spread{j}_counts >= 0)")
    for j in (1, 2, 3):
        db.execute(f"ALTER TABLE poses ADD COLUMN sd{j}_counts REAL CHECK (sd{j}_counts >= 0)")
    db.execute("ALTER TABLE sessions ADD COLUMN probe_id TEXT")
    db.execute("ALTER TABLE sessions ADD COLUMN probe_length_m REAL")


@migrations()
def m006_lab_records(db: Database) -> None:
    """What a calibration lab keeps: the audit trail (activations, releases, revokes, pose
    exclusions), who released a calibration, the temperature of a session and the
    station's certificate numbers."""
    db.execute(
        """CREATE TABLE audit (
            id INTEGER PRIMARY KEY,
            utc TEXT NOT NULL,
            actor TEXT,
            action TEXT NOT NULL,
            calibration_from INTEGER REFERENCES calibrations(id),
            calibration_to INTEGER REFERENCES calibrations(id),
            pose_id INTEGER REFERENCES poses(id),
            reason TEXT,
            detail_json TEXT NOT NULL DEFAULT '{}'
        )"""
    )
    db.execute("CREATE INDEX idx_audit_calibration_to ON audit(calibration_to)")
    db.execute("CREATE INDEX idx_audit_pose ON audit(pose_id)")
    db.execute(
        """CREATE TRIGGER audit_never_deleted BEFORE DELETE ON audit
           BEGIN SELECT RAISE(ABORT, 'the audit trail is never deleted'); END"""
    )
    db.execute(
        """CREATE TRIGGER audit_never_changed BEFORE UPDATE ON audit
           BEGIN SELECT RAISE(ABORT, 'the audit trail is never changed'); END"""
    )
    db.execute("ALTER TABLE calibrations ADD COLUMN released_by TEXT")
    db.execute("ALTER TABLE calibrations ADD COLUMN released_utc TEXT")
    db.execute("ALTER TABLE calibrations ADD COLUMN revoked_by TEXT")
    db.execute("ALTER TABLE calibrations ADD COLUMN revoked_utc TEXT")
    db.execute("ALTER TABLE sessions ADD COLUMN temperature_c REAL")
    db.execute(
        """CREATE TABLE certificates (
            number INTEGER PRIMARY KEY,
            issued_utc TEXT NOT NULL,
            calibration_id INTEGER REFERENCES calibrations(id),
            verification_sha256 TEXT,
            simulated INTEGER NOT NULL CHECK (simulated IN (0, 1))
        )"""
    )
    db.execute("CREATE INDEX idx_certificates_calibration ON certificates(calibration_id)")


@migrations()
def m007_session_duration(db: Database) -> None:
    """A session's duration by the monotonic clock: its end and start in UTC are wall-clock
    readings, and a clock set back during the session makes the end read before the start."""
    db.execute("ALTER TABLE sessions ADD COLUMN duration_s REAL")


@migrations()
def m008_interim_checks(db: Database) -> None:
    """The interim checks between calibrations: one value each, judged against control limits
    from the station's own history (``armcal check``, docs/verification.md)."""
    db.execute(
        """CREATE TABLE checks (
            id INTEGER PRIMARY KEY,
            created_utc TEXT NOT NULL,
            calibration_id INTEGER REFERENCES calibrations(id),
            session_id INTEGER REFERENCES sessions(id),
            kind TEXT NOT NULL CHECK (kind IN ('plate', 'bar')),
            value_mm REAL NOT NULL,
            in_control INTEGER NOT NULL CHECK (in_control IN (0, 1)),
            result_json TEXT NOT NULL
        )"""
    )
    db.execute("CREATE INDEX idx_checks_calibration ON checks(calibration_id)")


@migrations()
def m009_artefact_seatings(db: Database) -> None:
    """A verification pose may be a seating of the tip in one end of a calibrated bar: which bar,
    in which position, which end (its x, y, z are where the position puts that end)."""
    db.execute("ALTER TABLE poses ADD COLUMN artefact TEXT")
    db.execute("ALTER TABLE poses ADD COLUMN artefact_position TEXT")
    db.execute("ALTER TABLE poses ADD COLUMN artefact_end TEXT CHECK (artefact_end IS NULL OR artefact_end IN ('A', 'B'))")
