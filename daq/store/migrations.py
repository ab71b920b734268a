"""The database schema's versions: the sqlite-utils migrations.

:data:`migrations` is the ``"armcal"`` migration set applied by
:func:`daq.store.storage.open_store`.  A new version of the schema is a new
migration function appended here, never an edit of an applied one; the rows
it stores are the models of :mod:`daq.store.schema`.
"""

from __future__ import annotations

from typing import Any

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
def m008_import_rows_hash(db: Database) -> None:
    """An import's rows by their content (:class:`daq.store.tables.poses.RowsDigest`): the same poses under
    another file name, line ending or spacing are known as a repeat, which the bytes' hash misses."""
    db.execute("ALTER TABLE sessions ADD COLUMN rows_sha256 TEXT")
    db.execute("CREATE INDEX idx_sessions_rows_sha256 ON sessions(rows_sha256)")


@migrations()
def m009_plate_setup(db: Database) -> None:
    """The plate setup each session was captured on (``[station.plate] setup``: a re-clamp starts a
    new one), from the station configuration the session records; empty for older sessions."""
    db.execute("ALTER TABLE sessions ADD COLUMN plate_setup INTEGER CHECK (plate_setup >= 1)")


def _tagged(p: str) -> str:
    return f"{p}.hole IS NOT NULL AND {p}.hole != '' AND {p}.height_mm IS NOT NULL AND {p}.elbow IS NOT NULL"


LOCATION_KEY = ("CAST(round({p}.x_m * 1e6) AS INTEGER) || ',' || CAST(round({p}.y_m * 1e6) AS INTEGER) || ',' "
                "|| CAST(round({p}.z_m * 1e6) AS INTEGER) || ',' || coalesce({p}.elbow, '')")
"""A pose's location (target to the µm, and elbow), as ``pose_locations`` keys it."""
_PLANNED = "{p}.excluded = 0 AND {p}.purpose = 'calibration' AND " + _tagged("{p}")
_NOT_BULK = "NOT EXISTS (SELECT 1 FROM bulk_rows)"

# what an inserted pose adds to each trigger-kept table: the trigger's statement for one row
# (NEW), and the same counted over a range of ids at once (count_rows)
_ADD_ROW = {
    "pose_counts": """INSERT INTO pose_counts (purpose, excluded, n) SELECT {p}.purpose, {p}.excluded, {n}
        FROM {src} WHERE {where} {group} ON CONFLICT (purpose, excluded) DO UPDATE SET n = n + excluded.n""",
    "pose_locations": """INSERT INTO pose_locations (purpose, location, n) SELECT {p}.purpose, """ + LOCATION_KEY + """,
        {n} FROM {src} WHERE {p}.excluded = 0 AND {where} {group}
        ON CONFLICT (purpose, location) DO UPDATE SET n = n + excluded.n""",
    "slot_counts": """INSERT INTO slot_counts (hole, height_mm, elbow, purpose, excluded, n) SELECT {p}.hole,
        {p}.height_mm, {p}.elbow, {p}.purpose, {p}.excluded, {n} FROM {src} WHERE """ + _tagged("{p}") + """
        AND {where} {group} ON CONFLICT (hole, height_mm, elbow, purpose, excluded) DO UPDATE SET n = n + excluded.n""",
    "reading_counts": """INSERT INTO reading_counts (count1, count2, count3, hole, height_mm, elbow, n) SELECT
        {p}.count1, {p}.count2, {p}.count3, {p}.hole, {p}.height_mm, {p}.elbow, {n} FROM {src} WHERE """
        + _PLANNED + """ AND {where} {group}
        ON CONFLICT (count1, count2, count3, hole, height_mm, elbow) DO UPDATE SET n = n + excluded.n""",
}
_GROUPS = {"pose_counts": "1, 2", "pose_locations": "1, 2", "slot_counts": "1, 2, 3, 4, 5",
           "reading_counts": "1, 2, 3, 4, 5, 6"}


def _add_new_row(table: str) -> str:
    """The statement an insert trigger runs for the row ``NEW``."""
    return _ADD_ROW[table].format(p="NEW", n="1", src="(SELECT 1)", where="true", group="")


def count_rows(conn: Any, after_id: int, through_id: int) -> None:
    """Count the poses ``after_id < id <= through_id`` into every trigger-kept table at once.

    A bulk insert (:meth:`daq.store.tables.poses.PosesTable.import_records`) marks itself in
    ``bulk_rows``; the insert triggers then leave its rows alone and it calls this
    for each chunk it stored, in the same transaction: a few grouped statements
    a chunk instead of four trigger programs a row (an import of a million rows
    spent most of its time in them).
    """
    where = "poses.id > ? AND poses.id <= ?"
    for table, sql in _ADD_ROW.items():
        # NOT INDEXED: the rowid range, never an index walked whole to group by its order
        conn.execute(sql.format(p="poses", n="count(*)", src="poses NOT INDEXED", where=where,
                                group=f"GROUP BY {_GROUPS[table]}"), (after_id, through_id))


def recount_locations(conn: Any) -> None:
    """``location_counts`` from ``pose_locations`` (once a bulk insert has counted its rows there)."""
    conn.execute("INSERT INTO location_counts (purpose, n) SELECT purpose, count(*) FROM pose_locations WHERE n > 0"
                 " GROUP BY purpose ON CONFLICT (purpose) DO UPDATE SET n = excluded.n")


@migrations()
def m010_slot_and_reading_counts(db: Database) -> None:
    """What the plate map and the plan read, kept by triggers as ``pose_counts`` is: the poses at
    each slot (hole, height, elbow) by purpose and exclusion, and the non-excluded tagged
    calibration poses by identical counts and slot.  Grouping a million poses at each page or
    plan took seconds (a sort of every row); these tables hold at most a row a slot and a row
    a distinct reading.  A bulk insert counts its rows a chunk at a time instead of a trigger a
    row (``bulk_rows``, :func:`count_rows`)."""
    db.execute("CREATE TABLE bulk_rows (id INTEGER PRIMARY KEY CHECK (id = 1))")
    db.execute(
        """CREATE TABLE slot_counts (
            hole TEXT NOT NULL, height_mm REAL NOT NULL, elbow TEXT NOT NULL,
            purpose TEXT NOT NULL, excluded INTEGER NOT NULL, n INTEGER NOT NULL,
            PRIMARY KEY (hole, height_mm, elbow, purpose, excluded)
        ) WITHOUT ROWID"""
    )
    db.execute(
        """CREATE TABLE reading_counts (
            count1 INTEGER NOT NULL, count2 INTEGER NOT NULL, count3 INTEGER NOT NULL,
            hole TEXT NOT NULL, height_mm REAL NOT NULL, elbow TEXT NOT NULL, n INTEGER NOT NULL,
            PRIMARY KEY (count1, count2, count3, hole, height_mm, elbow)
        ) WITHOUT ROWID"""
    )
    last = db.execute("SELECT coalesce(max(id), 0) FROM poses").fetchone()[0]
    db.execute("DELETE FROM pose_counts")
    db.execute("DELETE FROM pose_locations")
    count_rows(db.conn, 0, last)  # every table from the poses themselves
    recount_locations(db.conn)
    # the insert triggers of pose_counts and pose_locations again, leaving a bulk insert's rows alone
    db.execute("DROP TRIGGER pose_counts_insert")
    db.execute("DROP TRIGGER pose_locations_insert")
    new = LOCATION_KEY.format(p="NEW")
    locations = f"""{_add_new_row("pose_locations")};
             INSERT INTO location_counts (purpose, n) SELECT NEW.purpose, 1 WHERE NEW.excluded = 0 AND
               (SELECT n FROM pose_locations WHERE purpose = NEW.purpose AND location = {new}) = 1
               ON CONFLICT (purpose) DO UPDATE SET n = n + 1"""
    # one trigger for the four tables: a bulk insert's rows then cost one trigger call each, not four
    body = "; ".join((_add_new_row("pose_counts"), locations, _add_new_row("slot_counts"),
                      _add_new_row("reading_counts")))
    db.execute(f"CREATE TRIGGER poses_counted_insert AFTER INSERT ON poses WHEN {_NOT_BULK} BEGIN {body}; END")
    slot_old = ("UPDATE slot_counts SET n = n - 1 WHERE " + _tagged("OLD") + " AND hole = OLD.hole AND"
                " height_mm = OLD.height_mm AND elbow = OLD.elbow AND purpose = OLD.purpose AND excluded = OLD.excluded")
    db.execute("CREATE TRIGGER slot_counts_update AFTER UPDATE OF hole, height_mm, elbow, purpose, excluded ON poses"
               f" BEGIN {slot_old}; {_add_new_row('slot_counts')}; END")
    reading_old = ("UPDATE reading_counts SET n = n - 1 WHERE " + _PLANNED.format(p="OLD") + " AND count1 = OLD.count1"
                   " AND count2 = OLD.count2 AND count3 = OLD.count3 AND hole = OLD.hole AND height_mm = OLD.height_mm"
                   " AND elbow = OLD.elbow")
    db.execute("CREATE TRIGGER reading_counts_update AFTER UPDATE OF count1, count2, count3, hole, height_mm, elbow,"
               f" purpose, excluded ON poses BEGIN {reading_old}; {_add_new_row('reading_counts')}; END")


@migrations()
def m011_interim_checks(db: Database) -> None:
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
def m012_artefact_seatings(db: Database) -> None:
    """A verification pose may be a seating of the tip in one end of a calibrated bar: which bar,
    in which position, which end (its x, y, z are where the position puts that end)."""
    db.execute("ALTER TABLE poses ADD COLUMN artefact TEXT")
    db.execute("ALTER TABLE poses ADD COLUMN artefact_position TEXT")
    db.execute("ALTER TABLE poses ADD COLUMN artefact_end TEXT CHECK (artefact_end IS NULL OR artefact_end IN ('A', 'B'))")
