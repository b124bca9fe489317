"""Exceptions of the job system; each docstring is its default message (Procrastinate style)."""

from __future__ import annotations


class JobError(Exception):
    """Something went wrong with a job."""

    def __init__(self, message: str | None = None) -> None:
        super().__init__(message or (self.__doc__ or "").strip())


class UnknownJobKind(JobError):
    """No job kind by that name; GET /api/v1/jobs/kinds lists them."""


class InvalidJobConfig(JobError):
    """The job's config does not match its kind's schema."""

    def __init__(self, message: str | None = None, *, errors: list | None = None) -> None:
        super().__init__(message)
        self.errors = errors or []


class LeaseLost(JobError):
    """This worker's lease on the job expired or was taken by another worker; it must stop
    the job and write nothing more."""


class JobNotFound(JobError):
    """No job with that id."""


class JobStateConflict(JobError):
    """The job is not in a state that allows this."""


class JobFailed(JobError):
    """The job's subprocess exited with an error."""
