"""Service settings, read from ``PROGVALVE_*`` environment variables (pydantic-settings).

=============================  ===============================================================
variable                       meaning
=============================  ===============================================================
``PROGVALVE_DATA_DIR``         directory of the SQLite store (default ``./var``)
``PROGVALVE_DATABASE_URL``     ``sqlite:///PATH``; default ``sqlite:///<data_dir>/progvalve.sqlite3``
``PROGVALVE_WORKERS``          size of the simulation process pool (default 2)
``PROGVALVE_MAX_UPLOAD_BYTES`` largest accepted flow-map CSV (default 2 MiB)
``PROGVALVE_HOST``/``_PORT``   where ``progvalve serve`` listens (127.0.0.1:8000)
=============================  ===============================================================
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

DATABASE_FILE = "progvalve.sqlite3"


class Settings(BaseSettings):
    """Configuration of one service instance."""

    model_config = SettingsConfigDict(env_prefix="PROGVALVE_", extra="ignore")

    data_dir: Path = Field(default=Path("var"), description="Directory of the embedded store.")
    database_url: str | None = Field(
        default=None,
        description="Database URL; only sqlite:///PATH is implemented. Default: a file "
        "under data_dir.",
    )
    workers: int = Field(default=2, ge=1, le=64, description="Simulation processes.")
    max_upload_bytes: int = Field(
        default=2 * 1024 * 1024, ge=1, description="Flow-map CSV size limit."
    )
    host: str = Field(default="127.0.0.1", description="Interface that `progvalve serve` binds.")
    port: int = Field(
        default=8000, ge=0, le=65535, description="Port that `progvalve serve` binds."
    )
    load_default_flowmaps: bool = Field(
        default=True, description="Load the shipped maps at first start."
    )
    prestart_workers: bool = Field(
        default=True,
        description="Start the worker processes at startup instead of at the first run.",
    )
    progress_interval_s: float = Field(
        default=0.02, gt=0.0, le=5.0, description="Wall-clock interval of live progress events (s)."
    )
    max_batch_runs: int = Field(
        default=1000, ge=1, description="Largest sweep a batch may expand to."
    )

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to a SQLite file under ``data_dir``."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / DATABASE_FILE).resolve()}"
