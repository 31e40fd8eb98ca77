"""Python client of the magnetic tentacle design service (imports httpx and api_schemas only).

>>> from client import DesignClient
>>> with DesignClient("http://127.0.0.1:8000") as api:          # doctest: +SKIP
...     request = api.scenario("A")
...     result = api.design(request)
...     print(result.status, result.metrics.shape_rms_x_m)

``client.plot.insertion(result, "fig.png")`` draws a result (needs the ``[plot]`` extra).
"""

from ._async import AsyncDesignClient
from ._base import DEFAULT_MAX_RETRIES, DEFAULT_TIMEOUT, RetryPolicy
from ._sync import DesignClient
from .errors import (
    APIConnectionError,
    APIResponseValidationError,
    APIStatusError,
    APITimeoutError,
    BadRequestError,
    ConflictError,
    DesignError,
    InvalidProblemError,
    JobCancelledError,
    JobError,
    JobFailedError,
    NotFoundError,
    RateLimitError,
    ServerError,
    SolveOverrunError,
    WaitTimeoutError,
)

__all__ = [
    "DEFAULT_MAX_RETRIES",
    "DEFAULT_TIMEOUT",
    "APIConnectionError",
    "APIResponseValidationError",
    "APIStatusError",
    "APITimeoutError",
    "AsyncDesignClient",
    "BadRequestError",
    "ConflictError",
    "DesignClient",
    "DesignError",
    "InvalidProblemError",
    "JobCancelledError",
    "JobError",
    "JobFailedError",
    "NotFoundError",
    "RateLimitError",
    "RetryPolicy",
    "ServerError",
    "SolveOverrunError",
    "WaitTimeoutError",
]
