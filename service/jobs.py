"""Job records in Redis: the source of truth for every job's status, progress and results.

Layout (all keys under `regiontx:`):
- `job:<id>`                    JSON of a `service.records.JobRecord`
- `owner:<owner>:jobs`          sorted set of job ids by creation time (listing, newest first)
- `status:<status>`             set of job ids per status (Prometheus jobs-by-status)
- `idem:<owner>:<key>`          job id remembered for an Idempotency-Key
- `expiry`                      sorted set of job ids by `expires_at` (the expiry sweep)
- `stats:duration:<status>`     hash: Prometheus-style histogram of run durations

`update` is atomic (WATCH/MULTI on the record) and refuses to move a job out of a final
state, so a worker finishing after a cancel cannot overwrite `canceled`. Job records are
`JobRecord`s in and out; upload records stay plain dicts (id, owner, key, filename, bytes,
created_at, expires_at).
"""

from __future__ import annotations

import base64
import binascii
import json
import random
import time
import uuid
from collections.abc import Callable, Mapping
from datetime import UTC, datetime, timedelta
from typing import Any

import redis

from service.records import FINAL_STATUSES, STATUSES, JobRecord

PREFIX = "regiontx:"
# Upper bounds (seconds) of the job-duration histogram buckets; +Inf is implied.
DURATION_BUCKETS = (1.0, 5.0, 15.0, 60.0, 300.0, 900.0, 3600.0, 4 * 3600.0, 12 * 3600.0)
_RETRIES = 200


class JobNotFoundError(KeyError):
    """No job record with that id (never created, deleted, or expired)."""


class FinalStateError(ValueError):
    """An update tried to change the status of a job that already finished."""


class CursorError(ValueError):
    """A listing cursor that this store did not produce."""


def utcnow() -> datetime:
    """Return the current time as an aware UTC datetime."""
    return datetime.now(UTC)


def isoformat(moment: datetime) -> str:
    """Return `moment` as ISO 8601 UTC with a `Z` suffix (microsecond precision)."""
    return moment.astimezone(UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


def parse_time(text: str | None) -> datetime | None:
    """Return the aware datetime of an ISO 8601 string written by `isoformat`, or None."""
    if not text:
        return None
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def new_job_id() -> str:
    """Return a fresh random job id (32 hex characters)."""
    return uuid.uuid4().hex


def new_record(owner: str, ttl: int, now: datetime | None = None, **fields: Any) -> JobRecord:
    """Return a complete queued job record for `owner`; `fields` override the defaults."""
    moment = now or utcnow()
    defaults = {
        "id": new_job_id(),
        "owner": owner,
        "created_at": isoformat(moment),
        "expires_at": isoformat(moment + timedelta(seconds=ttl)),
    }
    return JobRecord.model_validate({**defaults, **fields})


def _key(*parts: str) -> str:
    return PREFIX + ":".join(parts)


def _job_key(job_id: str) -> str:
    return _key("job", job_id)


def _owner_key(owner: str) -> str:
    return _key("owner", owner, "jobs")


def _status_key(status: str) -> str:
    return _key("status", status)


def _idem_key(owner: str, key: str) -> str:
    return _key("idem", owner, key)


_EXPIRY_KEY = _key("expiry")


def _text(value: bytes | str) -> str:
    return value.decode() if isinstance(value, bytes) else value


def _score(moment_text: str) -> float:
    moment = parse_time(moment_text)
    assert moment is not None
    return moment.timestamp()


def _encode_cursor(score: float, job_id: str) -> str:
    return base64.urlsafe_b64encode(f"{score!r}:{job_id}".encode()).decode().rstrip("=")


def _decode_cursor(cursor: str) -> tuple[float, str]:
    try:
        padded = cursor + "=" * (-len(cursor) % 4)
        score_text, job_id = base64.urlsafe_b64decode(padded).decode().split(":", 1)
        return float(score_text), job_id
    except (binascii.Error, UnicodeDecodeError, ValueError) as exc:
        raise CursorError(f"invalid cursor {cursor!r}: pass the next_cursor of a listing") from exc


class JobStore:
    """Job records in one Redis database; `ttl` is the result lifetime in seconds."""

    def __init__(self, redis_client: redis.Redis, ttl: int) -> None:
        self.redis = redis_client
        self.ttl = int(ttl)

    # -- single records -------------------------------------------------------------------

    def create(self, record: JobRecord | Mapping[str, Any]) -> JobRecord:
        """Store a new record; returns it.

        `record` is a JobRecord or its fields by name (missing ones get `new_record`
        defaults). Raises ValueError without an owner, for an unknown status or field, and
        when a job with that id exists.
        """
        if isinstance(record, JobRecord):
            full = record
        else:
            if "owner" not in record:
                raise ValueError("a job record needs an owner")
            if record.get("status", "queued") not in STATUSES:
                raise ValueError(f"unknown job status {record['status']!r}")
            fields = dict(record)
            full = new_record(fields.pop("owner"), self.ttl, **fields)
        job_id = full.id
        pipe = self.redis.pipeline(transaction=True)
        pipe.set(_job_key(job_id), full.to_json(), nx=True)
        pipe.zadd(_owner_key(full.owner), {job_id: _score(full.created_at)})
        pipe.sadd(_status_key(full.status), job_id)
        pipe.zadd(_EXPIRY_KEY, {job_id: _score(full.expires_at or full.created_at)})
        created, *_ = pipe.execute()
        if not created:
            raise ValueError(f"job {job_id} already exists")
        return full

    def get(self, job_id: str) -> JobRecord | None:
        """Return the record of `job_id`, or None when there is none."""
        raw = self.redis.get(_job_key(job_id))
        return None if raw is None else JobRecord.from_json(raw)

    def require(self, job_id: str) -> JobRecord:
        """Return the record of `job_id`; raises JobNotFoundError when there is none."""
        record = self.get(job_id)
        if record is None:
            raise JobNotFoundError(job_id)
        return record

    def update(self, job_id: str, **fields: Any) -> JobRecord:
        """Atomically merge `fields` into the record; returns the new record.

        Moving to `running` fills `started_at`, moving to a final status fills `finished_at`
        and restarts the result lifetime from then. Raises JobNotFoundError for a missing
        job, FinalStateError when the job is final and `fields` change its status, and
        ValueError for a field JobRecord does not have or a value of the wrong type.
        """
        return self._transact(job_id, lambda record: self._apply(record, fields))

    def raise_progress(self, job_id: str, progress: float) -> JobRecord:
        """Atomically set the job's progress to `progress` unless it is already at least that
        (or the job is final); returns the record. Tasks running side by side report through
        it, so the progress a client sees never goes backwards. Raises JobNotFoundError."""

        def change(record: JobRecord) -> JobRecord | None:
            if record.status in FINAL_STATUSES or record.progress >= progress:
                return None
            return self._apply(record, {"progress": progress})

        return self._transact(job_id, change)

    def request_cancel(self, job_id: str) -> JobRecord:
        """Ask a job to stop; returns the new record.

        A queued job becomes `canceled` at once (its task will not run it); a running job
        gets `cancel_requested` and the worker stops it at its next growth step; a finished
        job is returned unchanged.
        """

        def change(record: JobRecord) -> JobRecord | None:
            if record.status in FINAL_STATUSES:
                return None
            if record.status == "queued":
                return self._apply(record, {"status": "canceled", "cancel_requested": True})
            return self._apply(record, {"cancel_requested": True})

        return self._transact(job_id, change)

    def delete(self, job_id: str) -> bool:
        """Remove the record and every index entry of `job_id`; returns whether it existed."""
        record = self.get(job_id)
        if record is None:
            return False
        pipe = self.redis.pipeline(transaction=True)
        pipe.delete(_job_key(job_id))
        pipe.zrem(_owner_key(record.owner), job_id)
        for status in STATUSES:
            pipe.srem(_status_key(status), job_id)
        pipe.zrem(_EXPIRY_KEY, job_id)
        if record.idempotency_key:
            pipe.delete(_idem_key(record.owner, record.idempotency_key))
        pipe.execute()
        return True

    # -- listings and indexes ---------------------------------------------------------------

    def list(
        self,
        owner: str,
        status: str | None = None,
        limit: int = 20,
        cursor: str | None = None,
    ) -> tuple[list[JobRecord], str | None]:
        """Return up to `limit` of `owner`'s jobs, newest first, and the next page's cursor.

        The cursor is None on the last page. Raises CursorError for a cursor it did not make.
        """
        if status is not None and status not in STATUSES:
            raise ValueError(f"unknown status {status!r}; choose one of: {', '.join(STATUSES)}")
        if limit < 1:
            raise ValueError("limit must be at least 1")
        key = _owner_key(owner)
        after: tuple[float, str] | None = _decode_cursor(cursor) if cursor else None
        items: list[JobRecord] = []
        max_score: float | str = "+inf" if after is None else after[0]
        batch = max(limit * 2, 50)
        offset = 0
        while True:
            rows = self.redis.zrevrangebyscore(
                key, max_score, "-inf", start=offset, num=batch, withscores=True
            )
            if not rows:
                return items, None
            offset += len(rows)
            for raw_id, score in rows:
                job_id = _text(raw_id)
                # zrevrange orders equal scores by member descending; skip up to the cursor.
                if after is not None and score == after[0] and job_id >= after[1]:
                    continue
                record = self.get(job_id)
                if record is None or (status is not None and record.status != status):
                    continue
                items.append(record)
                if len(items) == limit:
                    return items, _encode_cursor(score, job_id)

    def find_idempotent(self, owner: str, key: str) -> JobRecord | None:
        """Return the job `owner` created earlier with Idempotency-Key `key`, or None."""
        job_id = self.redis.get(_idem_key(owner, key))
        if job_id is None:
            return None
        record = self.get(_text(job_id))
        if record is None:  # the job was deleted or expired: the key is free again
            self.redis.delete(_idem_key(owner, key))
        return record

    def remember_idempotent(self, owner: str, key: str, job_id: str) -> str:
        """Bind `key` to `job_id` unless already bound; returns the job id that holds the key.

        When two requests with the same key race, the first to get here wins and the other
        sees the winner's id (and should drop its own job).
        """
        idem = _idem_key(owner, key)
        if self.redis.set(idem, job_id, nx=True):
            self._transact(job_id, lambda record: record.changed(idempotency_key=key))
            return job_id
        holder = self.redis.get(idem)
        return _text(holder) if holder is not None else job_id

    def expired(self, now: datetime | None = None) -> list[str]:
        """Return the ids of jobs whose `expires_at` is at or before `now`."""
        moment = now or utcnow()
        return [
            _text(raw) for raw in self.redis.zrangebyscore(_EXPIRY_KEY, "-inf", moment.timestamp())
        ]

    def count_by_status(self) -> dict[str, int]:
        """Return the number of stored jobs in each status."""
        pipe = self.redis.pipeline(transaction=False)
        for status in STATUSES:
            pipe.scard(_status_key(status))
        return dict(zip(STATUSES, (int(n) for n in pipe.execute()), strict=True))

    def duration_histogram(self, status: str) -> tuple[list[tuple[float, int]], float, int]:
        """Return (cumulative bucket counts, sum of seconds, count) of finished run durations."""
        raw = self.redis.hgetall(_key("stats", "duration", status))
        values = {_text(k): float(v) for k, v in raw.items()}
        buckets = [(bound, int(values.get(repr(bound), 0))) for bound in DURATION_BUCKETS]
        count = int(values.get("count", 0))
        return buckets, values.get("sum", 0.0), count

    # -- internals -------------------------------------------------------------------------

    def _apply(self, record: JobRecord, fields: dict[str, Any]) -> JobRecord:
        new_status = fields.get("status", record.status)
        if new_status not in STATUSES:
            raise ValueError(f"unknown job status {new_status!r}")
        if record.status in FINAL_STATUSES and new_status != record.status:
            raise FinalStateError(
                f"job {record.id} is already {record.status}; cannot make it {new_status}"
            )
        changes = dict(fields)
        if new_status != record.status:
            now = utcnow()
            if new_status == "running" and not changes.get("started_at", record.started_at):
                changes["started_at"] = isoformat(now)
            if new_status in FINAL_STATUSES:
                if not fields.get("finished_at"):
                    changes["finished_at"] = isoformat(now)
                if "expires_at" not in fields:
                    finished = parse_time(changes["finished_at"]) or now
                    changes["expires_at"] = isoformat(finished + timedelta(seconds=self.ttl))
        return record.changed(**changes)

    def _transact(self, job_id: str, change: Callable[[JobRecord], JobRecord | None]) -> JobRecord:
        key = _job_key(job_id)
        for attempt in range(_RETRIES):
            with self.redis.pipeline(transaction=True) as pipe:
                try:
                    pipe.watch(key)
                    raw = pipe.get(key)
                    if raw is None:
                        raise JobNotFoundError(job_id)
                    record = JobRecord.from_json(raw)
                    updated = change(record)
                    if updated is None:
                        return record
                    pipe.multi()
                    pipe.set(key, updated.to_json())
                    self._queue_index_changes(pipe, record, updated)
                    pipe.execute()
                    return updated
                except redis.WatchError:
                    # Someone else wrote the record between WATCH and EXEC: back off a
                    # little (jittered, growing) so contending writers spread out.
                    time.sleep(random.uniform(0, 0.0005 * min(attempt + 1, 20)))
                    continue
        raise RuntimeError(f"job {job_id} is being updated too often to apply a change")

    def _queue_index_changes(
        self, pipe: redis.client.Pipeline, old: JobRecord, new: JobRecord
    ) -> None:
        if old.status != new.status:
            pipe.smove(_status_key(old.status), _status_key(new.status), new.id)
            if new.status in FINAL_STATUSES:
                self._queue_duration(pipe, new)
        if old.expires_at != new.expires_at and new.expires_at:
            pipe.zadd(_EXPIRY_KEY, {new.id: _score(new.expires_at)})

    @staticmethod
    def _queue_duration(pipe: redis.client.Pipeline, record: JobRecord) -> None:
        started = parse_time(record.started_at)
        finished = parse_time(record.finished_at)
        if started is None or finished is None:
            return  # canceled before it ran: no run duration
        seconds = max(0.0, (finished - started).total_seconds())
        key = _key("stats", "duration", record.status)
        for bound in DURATION_BUCKETS:
            if seconds <= bound:
                pipe.hincrby(key, repr(bound), 1)
        pipe.hincrby(key, "count", 1)
        pipe.hincrbyfloat(key, "sum", seconds)


def _upload_key(upload_id: str) -> str:
    return _key("upload", upload_id)


_UPLOAD_EXPIRY_KEY = _key("uploads", "expiry")


class UploadStore:
    """Records of files sent with `POST /v1/uploads`, waiting to be named by a job.

    An upload is consumed by the job that uses it (its file moves into the job's folder).
    Unused uploads expire after `ttl` seconds like results do (`expired` lists them).
    """

    def __init__(self, redis_client: redis.Redis, ttl: int) -> None:
        self.redis = redis_client
        self.ttl = int(ttl)

    def create(
        self, owner: str, key: str, filename: str, size: int, upload_id: str | None = None
    ) -> dict[str, Any]:
        """Store and return a new upload record (under `upload_id` when given)."""
        now = utcnow()
        record = {
            "id": upload_id or new_job_id(),
            "owner": owner,
            "key": key,
            "filename": filename,
            "bytes": int(size),
            "created_at": isoformat(now),
            "expires_at": isoformat(now + timedelta(seconds=self.ttl)),
        }
        pipe = self.redis.pipeline(transaction=True)
        pipe.set(_upload_key(record["id"]), json.dumps(record))
        pipe.zadd(_UPLOAD_EXPIRY_KEY, {record["id"]: _score(record["expires_at"])})
        pipe.execute()
        return record

    def get(self, upload_id: str) -> dict[str, Any] | None:
        """Return the upload record, or None."""
        raw = self.redis.get(_upload_key(upload_id))
        return None if raw is None else json.loads(raw)

    def delete(self, upload_id: str) -> bool:
        """Remove the upload record; returns whether it existed (its file stays)."""
        pipe = self.redis.pipeline(transaction=True)
        pipe.delete(_upload_key(upload_id))
        pipe.zrem(_UPLOAD_EXPIRY_KEY, upload_id)
        removed, _ = pipe.execute()
        return bool(removed)

    def claim(self, upload_id: str) -> dict[str, Any] | None:
        """Atomically take an upload for a job (one job per upload); None if already taken."""
        pipe = self.redis.pipeline(transaction=True)
        pipe.getdel(_upload_key(upload_id))
        pipe.zrem(_UPLOAD_EXPIRY_KEY, upload_id)
        raw, _ = pipe.execute()
        return None if raw is None else json.loads(raw)

    def expired(self, now: datetime | None = None) -> list[str]:
        """Return the ids of uploads whose `expires_at` is at or before `now`."""
        moment = now or utcnow()
        return [
            _text(raw)
            for raw in self.redis.zrangebyscore(_UPLOAD_EXPIRY_KEY, "-inf", moment.timestamp())
        ]
