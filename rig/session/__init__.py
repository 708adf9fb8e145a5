"""session: one HDF5 file per session: its layout, the writer a run appends to, the reader.
May import drivers' vocabulary and model only; rig.run, rig.live and rig.offline build on it.
Behind this facade: writer.py (SessionWriter), reader.py (Session, open), recover.py, layout.py.
"""

# the session API: `import rig.session as S; S.open(p)`; the names below are re-exported
from rig.session.create import git_commit, package_version  # noqa: F401
from rig.session.layout import (  # noqa: F401
    DEFLATE_LEVEL,
    KINDS,
    LAYOUT_VERSION,
    LIBVER,
    MAX_CHUNK_S,
    MAX_CHUNK_SAMPLES,
    NOT_WRITTEN,
    RESERVE_BYTES,
    STATUSES,
    STEP_STATUSES,
    _EVENT_DT,
    _STATE_DT,
    Clock,
    SessionDiskFull,
    SessionFileError,
    _iso,
    chunk_samples_for,
    default_clocks,
)
from rig.session.naming import list_sessions, sanitize_name, session_filename
from rig.session.reader import Session, open, open_or_raise  # noqa: A004 - S.open(p) is the API
from rig.session.stepinfo import StepInfo
from rig.session.recover import RecoverResult, clean_stale_parts, recover
from rig.session.series import MeasureWindow
from rig.session.source import SessionSource
from rig.session.space import FreeSpace, check_free_space, estimate_session_bytes
from rig.session.superblock import Superblock, lookup3, superblock  # noqa: F401
from rig.session.writer import SessionWriter

__all__ = [
    "SessionWriter",
    "Session",
    "StepInfo",
    "Clock",
    "open",
    "list_sessions",
    "sanitize_name",
    "session_filename",
    "LAYOUT_VERSION",
    "STATUSES",
    "STEP_STATUSES",
    "KINDS",
    "SessionFileError",
    "SessionDiskFull",
    "default_clocks",
    "recover",
    "RecoverResult",
    "estimate_session_bytes",
    "check_free_space",
    "FreeSpace",
    "clean_stale_parts",
    "open_or_raise",
    "superblock",
    "Superblock",
    "MeasureWindow",
    "SessionSource",
]
