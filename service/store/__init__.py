"""The SQLite store: the one owner of persistence (see ``store.py``)."""

from gazetable.service.store.lock import DataDirLock, StoreError, StoreLockedError
from gazetable.service.store.schema import SCHEMA_VERSION, SchemaError
from gazetable.service.store.store import DB_NAME, SessionEnd, Store, gaze_row, open_store

__all__ = ["DB_NAME", "DataDirLock", "SCHEMA_VERSION", "SchemaError", "SessionEnd", "Store", "StoreError",
           "StoreLockedError", "gaze_row", "open_store"]
