"""The station's data on disk: one SQLite file and the files written from it.

:mod:`daq.store.schema` (the rows), :mod:`daq.store.migrations` (the tables'
versions), :mod:`daq.store.names` (pose purposes, export formats: no sqlite),
:mod:`daq.store.storage` (the ``Store``: poses, sessions, calibrations,
verifications), :mod:`daq.store.csvio` (CSV
import, streamed and all-or-nothing), :mod:`daq.store.export` (a calibration
as CSV or JSON), :mod:`daq.store.files` (the one atomic file writer, which
never writes over a database), :mod:`daq.store.guard` (the files the store
trusts: checked where it opens the database and around every write).
"""
