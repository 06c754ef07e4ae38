"""When an output was made, as every output records it: reproducible when asked.

``SOURCE_DATE_EPOCH`` (the reproducible-builds convention: seconds since 1970 UTC) fixes the
date every field and asset records, so that two runs of the same work (in this process or on
Dask) write the same bytes; without it the date is now.
"""

from __future__ import annotations

import datetime
import os


def source_date(epoch: str | None = None) -> str:
    """Now, or ``epoch`` (default ``$SOURCE_DATE_EPOCH``), as an ISO 8601 UTC date to the
    second."""
    epoch = epoch if epoch is not None else os.environ.get("SOURCE_DATE_EPOCH")
    when = (datetime.datetime.fromtimestamp(int(epoch), datetime.timezone.utc) if epoch
            else datetime.datetime.now(datetime.timezone.utc))
    return when.isoformat(timespec="seconds")
