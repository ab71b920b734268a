"""The station's tables, one object each, reached from a :class:`~daq.store.storage.Store`.

Each module here is the one place for its table's SQL text (sqlite-utils' ``Table`` is
the model); the store keeps the connection, the transactions, the migrations and the
file guard:

==========================  ==================  =============================================
``store.poses``             ``poses``,          tagged readings: add, import, exclude, read,
                            ``pose_counts``,    count (poses.py; as columns: pose_columns.py)
                            ``location_counts``
``store.sessions``          ``sessions``        captures and imports (sessions.py)
``store.board``             ``station_board``   the station's board (sessions.py)
``store.calibrations``      ``calibrations``,   fits, the active one, release, revoke
                            ``activations``     (calibrations.py)
``store.audit``             ``audit``           the trail of who changed what (audit.py)
``store.checks``            ``checks``          interim checks (checks.py)
``store.verifications``     ``verifications``   E and L results (verifications.py)
``store.certificates``      ``certificates``    certificate numbers (certificates.py)
==========================  ==================  =============================================
"""

from daq.store.tables.audit import AuditTable
from daq.store.tables.base import Table
from daq.store.tables.calibrations import CalibrationsTable, FittedValues
from daq.store.tables.certificates import CertificatesTable
from daq.store.tables.checks import ChecksTable
from daq.store.tables.poses import ImportSource, PoseSessionSpan, PosesTable
from daq.store.tables.sessions import NewSession, SessionsTable, StationBoardTable
from daq.store.tables.verifications import VerificationsTable

__all__ = ["AuditTable", "CalibrationsTable", "CertificatesTable", "ChecksTable", "FittedValues", "ImportSource", "NewSession", "PoseSessionSpan", "PosesTable", "SessionsTable", "StationBoardTable", "Table", "VerificationsTable"]
