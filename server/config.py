"""Service settings, read from ``PROGVALVE_*`` environment variables (pydantic-settings).

=============================  ===============================================================
variable                       meaning
=============================  ===============================================================
``PROGVALVE_DATA_DIR``         directory of the SQLite store (default ``./var``)
``PROGVALVE_DATABASE_URL``     ``sqlite:///PATH``; default ``sqlite:///<data_dir>/progvalve.sqlite3``
``PROGVALVE_WORKERS``          size of the simulation process pool (default 2)
``PROGVALVE_MAX_UPLOAD_BYTES`` largest accepted flow-map CSV (default 2 MiB)
``PROGVALVE_MAX_LOG_BYTES``    largest accepted measured log (default 50 MiB)
``PROGVALVE_MAX_CHART_BYTES``  largest accepted chart file, PDF or image (default 20 MiB)
``PROGVALVE_CHART_TIMEOUT_S``  longest time a chart file is read or rendered (default 60 s)
``PROGVALVE_CHART_MEMORY_BYTES`` memory a chart reader may use (default 1.5 GiB)
``PROGVALVE_HOST``/``_PORT``   where ``progvalve serve`` listens (127.0.0.1:8000)
``PROGVALVE_API_TOKEN``        bearer token required by mutating ``/api`` requests (unset: none)
``PROGVALVE_CORS_ORIGINS``     comma-separated origins allowed by CORS (unset: CORS closed)
``PROGVALVE_MAX_QUEUED``       most queued runs; more gets 429 (default 10000)
``PROGVALVE_MAX_DURATION_S``   longest ``duration_s`` of a run at the API (default 600 s)
``PROGVALVE_MAX_BATCH_RUNS``   largest batch (default 1000, at most 10000)
``PROGVALVE_MAX_LARGE_SERIES`` large series responses sent at once; more get 503 (default 2)
``PROGVALVE_REQUEST_HEAD_TIMEOUT_S`` longest time for a request's head to arrive (10 s)
``PROGVALVE_REQUEST_BODY_TIMEOUT_S`` longest time for a request's body to arrive (60 s)
``PROGVALVE_KEEP_ALIVE_S``     idle time after which a kept-alive connection closes (5 s)
``PROGVALVE_LIST_CACHE_S``     how long a rendered list response is served again (0.25 s)
``PROGVALVE_SCENE``            start the viser 3D scene, served at ``/viser/`` (default true)
``PROGVALVE_SCENE_PORT``       local port of the viser server on 127.0.0.1 (default 0: free)
``PROGVALVE_DASK_SCHEDULER``   Dask scheduler address for all work (unset: local spawn pool)
``PROGVALVE_MAX_ATTEMPTS``     most starts of a run interrupted by a crash (default 3)
``PROGVALVE_CACHE_DIR``        compiled-kernel cache (default ``<data_dir>/kernel-cache``)
``PROGVALVE_WORKER_NICENESS``  CPU niceness of the local pool's workers (default 10)
``PROGVALVE_MAX_LOGGED_VALUES`` most logged values (samples × series) of one run (30 M)
``PROGVALVE_MAX_PLANT_STEPS``  most plant integration steps of one run (10 M)
``PROGVALVE_MAX_STORE_BYTES``  quota of the store; a write beyond it gets 507 (default 10 GiB)
``PROGVALVE_ALLOWED_HOSTS``    names accepted in ``Host`` besides loopback and the bind host
``PROGVALVE_SEND_TIMEOUT_S``   most a response may wait for a client not reading it (120 s)
``PROGVALVE_MAX_LOG_LINE_BYTES`` longest line of a measured log (64 KiB)
``PROGVALVE_MAX_LOG_COLUMNS``  most columns of a measured log (1024)
=============================  ===============================================================

:func:`environment_problems` lists the ``PROGVALVE_*`` variables that no setting reads, each
with the closest known name, and tells which of them look like a secret (a token that the
server would otherwise silently run without).
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DATABASE_FILE = "progvalve.sqlite3"
CACHE_DIR = "kernel-cache"
MAX_BATCH_RUNS = 10_000
"""Hard ceiling of the ``max_batch_runs`` setting."""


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
    max_log_bytes: int = Field(
        default=50 * 1024 * 1024, ge=1, description="Measured-log CSV size limit."
    )
    max_chart_bytes: int = Field(
        default=20 * 1024 * 1024, ge=1, description="Chart file (PDF, PNG, JPEG) size limit."
    )
    chart_timeout_s: float = Field(
        default=60.0,
        gt=0.0,
        le=3600.0,
        description="Longest time the reader of a chart file may take (s); longer → 422.",
    )
    chart_memory_bytes: int = Field(
        default=1536 * 1024 * 1024,
        ge=64 * 1024 * 1024,
        description="Memory the reader of a chart file may use beyond its start; more → 422.",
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
        default=1000,
        ge=1,
        le=MAX_BATCH_RUNS,
        description=f"Largest sweep a batch may expand to (at most {MAX_BATCH_RUNS}).",
    )
    max_queued: int = Field(
        default=10_000,
        ge=1,
        description="Most runs waiting in the queue; a request that would exceed it gets 429.",
    )
    max_duration_s: float = Field(
        default=600.0,
        gt=0.0,
        le=3600.0,
        description="Longest simulated duration_s a run may ask for through the API (s).",
    )
    max_logged_values: int = Field(
        default=30_000_000,
        ge=1_000,
        le=1_000_000_000,
        description="Most logged values (samples × series) of one run; a run config, batch "
        "run or tuning scenario over it gets 422 before it is accepted. The default holds a "
        "600 s run at 1 kHz (about 240 MB of float64 in a worker).",
    )
    max_plant_steps: int = Field(
        default=10_000_000,
        ge=1_000,
        le=10_000_000_000,
        description="Most plant integration steps (samples × plant_substeps) of one run; more "
        "gets 422 before the run is accepted.",
    )
    max_store_bytes: int = Field(
        default=10 * 1024**3,
        ge=1024 * 1024,
        description="Quota of the store (bytes of live data in the SQLite file, plus what the "
        "queued and running runs' series may need): a write beyond it gets 507, one request "
        "larger than the whole quota 413; nothing is stored.",
    )
    allowed_hosts: str = Field(
        default="",
        description="Comma-separated host names accepted in the Host header besides the "
        "loopback names and the bind host (e.g. progvalve.example.org); '*' accepts any. "
        "Other hosts get 421 (DNS rebinding).",
    )
    send_timeout_s: float = Field(
        default=120.0,
        gt=0.0,
        le=3600.0,
        description="A response that has waited this long in all for a client that does not "
        "read it (the send buffer full) is cut off and its connection closed (s).",
    )
    max_log_line_bytes: int = Field(
        default=64 * 1024,
        ge=256,
        le=64 * 1024 * 1024,
        description="Longest line of a measured log (bytes); a longer one gets 422 naming "
        "the line before the file is parsed.",
    )
    max_log_columns: int = Field(
        default=1024,
        ge=8,
        le=1_000_000,
        description="Most columns of a measured log's header; more gets 422 naming the line "
        "before the file is parsed.",
    )
    max_large_series: int = Field(
        default=2,
        ge=1,
        le=64,
        description="Large series responses (over 250,000 values) sent at once; one more "
        "gets 503 with Retry-After.",
    )
    request_head_timeout_s: float = Field(
        default=10.0,
        gt=0.0,
        le=600.0,
        description="A connection whose request line and headers take longer is closed (s).",
    )
    request_body_timeout_s: float = Field(
        default=60.0,
        gt=0.0,
        le=3600.0,
        description="A connection whose request body takes longer after its head is closed (s).",
    )
    keep_alive_s: int = Field(
        default=5, ge=1, le=600, description="Idle kept-alive connections close after (s)."
    )
    list_cache_s: float = Field(
        default=0.25,
        ge=0.0,
        le=10.0,
        description="List responses (GET /api/runs, /api/batches, ...) are rendered at most "
        "once per this time; any write renders them afresh (0 = no cache).",
    )
    api_token: SecretStr | None = Field(
        default=None,
        description="When set, POST/PUT/PATCH/DELETE under /api need "
        "`Authorization: Bearer <token>`; GETs stay open.",
    )
    cors_origins: str = Field(
        default="",
        description="Comma-separated origins allowed by CORS (e.g. http://localhost:5173); "
        "empty = no CORS headers at all.",
    )
    scene: bool = Field(
        default=True,
        description="Start the viser 3D scene in the lifespan (reached through /viser/).",
    )
    scene_port: int = Field(
        default=0,
        ge=0,
        le=65535,
        description="Port of the viser server, bound to 127.0.0.1 only (0 = a free port).",
    )

    @field_validator("api_token", mode="after")
    @classmethod
    def _clean_token(cls, value: SecretStr | None) -> SecretStr | None:
        """Surrounding whitespace (a pasted newline) is dropped; a token that a client could
        not send in an ``Authorization`` header (spaces, control or non-ASCII characters
        inside) is refused at start."""
        if value is None:
            return None
        token = value.get_secret_value().strip()
        if any(not 0x21 <= ord(ch) <= 0x7E for ch in token):
            raise ValueError(
                "PROGVALVE_API_TOKEN may hold only visible ASCII characters (no spaces inside)"
            )
        return SecretStr(token)

    dask_scheduler: str | None = Field(
        default=None,
        description="Address of a Dask scheduler (e.g. tcp://10.0.0.5:8786): runs, "
        "calibrations and tunings go to its workers. Unset: the local spawn pool.",
    )
    max_attempts: int = Field(
        default=3,
        ge=1,
        le=100,
        description="Most times a run is started: a run left running by a crash of the "
        "service is queued again at the next start until it has been started this often.",
    )
    worker_niceness: int = Field(
        default=10,
        ge=0,
        le=19,
        description="CPU niceness of the local pool's workers (higher: the API process and "
        "other programs come first).",
    )
    cache_dir: Path | None = Field(
        default=None,
        description="Cache of the compiled kernels of the workers; default under data_dir.",
    )

    @property
    def resolved_cache_dir(self) -> Path:
        """The kernel cache directory, defaulting to ``<data_dir>/kernel-cache``."""
        return (self.cache_dir or self.data_dir / CACHE_DIR).resolve()

    @property
    def allowed_host_list(self) -> list[str]:
        """The extra host names of ``allowed_hosts`` (lower case, without ports)."""
        return [h.strip().lower() for h in self.allowed_hosts.split(",") if h.strip()]

    @property
    def cors_origin_list(self) -> list[str]:
        """The CORS origins as a list (empty: CORS closed)."""
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]

    @property
    def token(self) -> str | None:
        """The API token, or None when mutating requests need none."""
        if self.api_token is None or not self.api_token.get_secret_value():
            return None
        return self.api_token.get_secret_value()

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to a SQLite file under ``data_dir``."""
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / DATABASE_FILE).resolve()}"


ENV_PREFIX = "PROGVALVE_"
OTHER_VARIABLES = frozenset(
    {
        "PROGVALVE_CACHE_DIR",  # the library's kernel cache (docs/service/settings.md)
        "PROGVALVE_COLD_START",  # the library's runs while the engine builds (progvalve.warmup)
        "PROGVALVE_DASK_SCHEDULER",  # read by progvalve.batch as well
        "PROGVALVE_URL",  # progvalve.client's default server
        "PROGVALVE_EXAMPLE_QUICK",  # the examples' short mode
        "PROGVALVE_FUZZ_EXAMPLES",  # the API fuzz test
        "PROGVALVE_CHROMIUM",  # the browser tests' Chromium
    }
)
"""``PROGVALVE_*`` variables read outside :class:`Settings` (by the library, the client, the
examples and the tests)."""
_SECRET_WORDS = re.compile(r"TOKEN|SECRET|PASSW|PASSPHRASE|CREDENTIAL|AUTH|BEARER|KEY")


def known_variables() -> frozenset[str]:
    """Every ``PROGVALVE_*`` variable something of the project reads."""
    fields = {ENV_PREFIX + name.upper() for name in Settings.model_fields}
    return frozenset(fields) | OTHER_VARIABLES


@dataclass(frozen=True)
class UnknownVariable:
    """A ``PROGVALVE_*`` environment variable that nothing reads."""

    name: str
    closest: str | None
    """The most similar known variable, if any is close."""
    secret: bool
    """The name looks like a token, a password or a key."""

    def message(self) -> str:
        hint = f"; did you mean {self.closest}?" if self.closest else ""
        return f"{self.name} is not a progvalve setting and is ignored{hint}"


def environment_problems(environ: Mapping[str, str]) -> list[UnknownVariable]:
    """The ``PROGVALVE_*`` variables of ``environ`` that no setting reads, sorted by name."""
    known = known_variables()
    suffixes = sorted(k.removeprefix(ENV_PREFIX) for k in known)
    out = []
    for name in sorted(environ):
        upper = name.upper()
        if not upper.startswith(ENV_PREFIX) or upper in known:
            continue
        suffix = upper.removeprefix(ENV_PREFIX)
        close = difflib.get_close_matches(suffix, suffixes, n=1, cutoff=0.6)
        secret = _SECRET_WORDS.search(suffix) is not None
        out.append(UnknownVariable(name, ENV_PREFIX + close[0] if close else None, secret))
    return out
