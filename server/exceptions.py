"""Errors of the service layer, free of web-framework imports.

:mod:`progvalve_server.error_responses` maps them (and the domain errors of
:mod:`progvalve.errors`) to HTTP responses in one place.
"""

from __future__ import annotations


class ServiceError(Exception):
    """Base class of the errors the service reports to a client."""


class NotFoundError(ServiceError):
    """An unknown id (→ 404)."""

    def __init__(self, kind: str, ident: str) -> None:
        self.kind = kind
        self.ident = ident
        super().__init__(f"{kind} {ident!r} not found")


class ConflictError(ServiceError):
    """The request clashes with the current state, e.g. deleting a map in use (→ 409)."""


class PayloadTooLargeError(ServiceError):
    """An upload over the size limit (→ 413)."""


class InvalidInputError(ServiceError):
    """A request value that is well-formed JSON but unusable (→ 422).

    Parameters
    ----------
    loc:
        Location in the request as FastAPI reports it, e.g. ``("body", "flowmap_id")`` or
        ``("query", "fields")``.
    message:
        What is wrong, including the value received.
    field:
        Dotted path of the offending run-config field, when there is one.
    kind:
        Error type reported to the client (``config_error`` for run-config values).
    also:
        Further bad values of the same request, reported with this one (each one item).
    """

    def __init__(
        self,
        loc: tuple[str | int, ...],
        message: str,
        *,
        field: str | None = None,
        kind: str = "value_error",
        also: tuple[InvalidInputError, ...] = (),
    ) -> None:
        self.loc = loc
        self.message = message
        self.field = field
        self.kind = kind
        self.also = also
        super().__init__(f"{field or '.'.join(map(str, loc))}: {message}")


class QueueFullError(ServiceError):
    """Accepting the request would queue more runs than the limit allows (→ 429)."""


class ServiceBusyError(ServiceError):
    """The server is sending as many large responses as it allows at once (→ 503 with
    ``Retry-After``)."""

    def __init__(self, message: str, *, retry_after_s: int) -> None:
        self.retry_after_s = retry_after_s
        super().__init__(message)


class StorageError(ServiceError):
    """The store cannot be read or written: disk full (→ 507), or read-only, failing or
    locked (→ 503). The transaction it interrupted was rolled back; nothing was half-written.

    Parameters
    ----------
    message:
        What failed, for the client and the log.
    full:
        True when the disk (or the database's size limit) is full.
    """

    def __init__(self, message: str, *, full: bool = False) -> None:
        self.full = full
        super().__init__(message)

    @property
    def status_code(self) -> int:
        return 507 if self.full else 503
