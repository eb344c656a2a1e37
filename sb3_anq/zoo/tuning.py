"""
Distributed tuning that survives a killed worker: ``-optimize --storage S --study-name N``.

A worker killed mid-trial (SIGKILL, a lost machine) cannot tell the study that its trial ended, so
the trial would stay RUNNING forever, and the zoo's ``--max-total-trials`` counts RUNNING trials:
a restarted worker would stop one trial short. For ``--algo anq`` the zoo's storage is replaced by
one with a heartbeat:

- a database URL (PostgreSQL, MySQL, SQLite): Optuna's own, ``RDBStorage(url, heartbeat_interval,
  grace_period, heartbeat_stale_trial_callback=RetryHeartbeatStaleTrialCallback)``;
- a journal file (``.log``): :class:`HeartbeatJournalStorage`, the same protocol (Optuna's
  ``BaseHeartbeat``) recorded in the journal itself. A trial whose worker ran on this machine and is
  gone is stale at once; otherwise when its last heartbeat is older than the grace period.

Optuna fails stale trials at the start of each trial and queues a copy of each (same parameters,
``WAITING``), which the next free worker runs. A worker also does so before the zoo counts the
trials, waiting up to the grace period when the study looks full only because of RUNNING trials.

A journal record cut mid-line (a worker killed while it wrote, a full disk) would make the journal
unreadable once the next record is appended to it: :class:`RepairingJournalFileBackend` sets such
a record aside (into ``<journal>.torn``, kept) before each append and when a worker opens the journal.
"""

from __future__ import annotations

import functools
import json
import os
import socket
import sys
import time
import warnings
from typing import Any, Callable

import optuna
from optuna.storages import BaseStorage, JournalStorage, RDBStorage, RetryHeartbeatStaleTrialCallback
from optuna.storages._heartbeat import BaseHeartbeat
from optuna.storages.journal import JournalFileBackend, JournalFileSymlinkLock
from optuna.storages.journal._file import get_lock_file
from optuna.trial import FrozenTrial, TrialState

#: Seconds between two heartbeats of a running trial (environment: SB3_ANQ_HEARTBEAT_INTERVAL).
HEARTBEAT_INTERVAL = 20
#: Seconds without a heartbeat after which a running trial counts as dead (SB3_ANQ_HEARTBEAT_GRACE).
GRACE_PERIOD = 60
#: Times the parameters of a trial whose worker died are tried again.
MAX_RETRY = 2
#: Seconds after which a journal lock left by a killed writer is broken (Optuna's default is 30). A
#: live writer holds it for one append and fsync.
JOURNAL_LOCK_GRACE_PERIOD = 5
#: The trial system attribute of a journal trial's heartbeat.
HEARTBEAT_KEY = "sb3_anq:heartbeat"


def heartbeat_settings() -> tuple[int, int]:
    """``(interval, grace period)`` in seconds: the defaults above or the environment's."""
    interval = int(os.environ.get("SB3_ANQ_HEARTBEAT_INTERVAL", HEARTBEAT_INTERVAL))
    grace = int(os.environ.get("SB3_ANQ_HEARTBEAT_GRACE", max(GRACE_PERIOD, 3 * interval)))
    if interval <= 0 or grace <= interval:
        raise ValueError(f"SB3_ANQ_HEARTBEAT_INTERVAL ({interval}) must be > 0 and below SB3_ANQ_HEARTBEAT_GRACE ({grace}).")
    return interval, grace


def make_storage(storage: str) -> BaseStorage:
    """The storage the zoo would open for ``--storage storage``, with a heartbeat and a retry of dead trials."""
    interval, grace = heartbeat_settings()
    with warnings.catch_warnings():  # heartbeats and the retry callback are "experimental" in Optuna
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        retry = RetryHeartbeatStaleTrialCallback(max_retry=MAX_RETRY)
        if storage.endswith(".log"):  # the zoo's rule for a journal file
            os.makedirs(os.path.dirname(os.path.abspath(storage)), exist_ok=True)
            lock = JournalFileSymlinkLock(storage, grace_period=JOURNAL_LOCK_GRACE_PERIOD)
            return HeartbeatJournalStorage(RepairingJournalFileBackend(storage, lock_obj=lock), interval, grace, retry)
        # pool_pre_ping: connections that a restart of the server closed are opened again, not used
        return RetryingRDBStorage(storage, engine_kwargs={"pool_pre_ping": True}, heartbeat_interval=interval,
                                  grace_period=grace, heartbeat_stale_trial_callback=retry)


#: Seconds a database storage call is tried again for while the server does not answer (a restart).
STORAGE_RETRY_SECONDS = 60.0


class StorageUnavailableError(RuntimeError):
    """The database of a study did not answer for ``STORAGE_RETRY_SECONDS``."""


class RetryingRDBStorage(RDBStorage):
    """
    Optuna's ``RDBStorage`` whose calls are tried again, with growing pauses up to
    ``STORAGE_RETRY_SECONDS``, while the database does not answer (a restart, a dropped connection):
    without, a trial that ends during a restart takes its worker down with Optuna's
    ``UnboundLocalError``. After that time a :class:`StorageUnavailableError` says what happened.
    A write the server committed but whose answer was lost is retried like any other: Optuna refuses
    the repeat of a trial's end (``UpdateFinishedTrialError``), other writes repeat a value.
    """


def _unavailable(error: BaseException) -> bool:
    """Whether ``error`` is the database not answering (rather than a query it refused)."""
    import sqlalchemy.exc

    cause = error.__cause__ if isinstance(error, optuna.exceptions.StorageInternalError) else error
    return isinstance(cause, (sqlalchemy.exc.OperationalError, sqlalchemy.exc.InterfaceError)) or (
        isinstance(cause, sqlalchemy.exc.DBAPIError) and cause.connection_invalidated)


def _retrying(name: str) -> Callable[..., Any]:
    method = getattr(RDBStorage, name)

    @functools.wraps(method)
    def call(self: RetryingRDBStorage, *args: Any, **kwargs: Any) -> Any:
        import sqlalchemy.engine

        started, pause = time.monotonic(), 0.5
        while True:
            try:
                return method(self, *args, **kwargs)
            except Exception as error:  # noqa: PERF203  (a loop of retries)
                if not _unavailable(error):
                    raise
                waited = time.monotonic() - started
                if waited >= STORAGE_RETRY_SECONDS:
                    url = sqlalchemy.engine.make_url(self.url).render_as_string(hide_password=True)
                    raise StorageUnavailableError(
                        f"the Optuna storage {url} did not answer for {waited:.0f} s ({type(error.__cause__ or error).__name__} "
                        f"in {name}): start the worker again once the database is back; a trial it ran is failed "
                        "and tried again by the heartbeat") from error
                print(f"sb3-anq: the Optuna storage does not answer ({name}): trying again in {pause:.1f} s", file=sys.stderr)
                time.sleep(pause)
                pause = min(2 * pause, 8.0)

    return call


# The public calls, the heartbeat's, and those Optuna's cache in front of the storage (_CachedStorage) makes.
for _name in [name for name in dir(BaseStorage) if not name.startswith("_") and name != "remove_session"] + [
        "record_heartbeat", "_get_stale_trial_ids", "_create_new_trial", "_set_trial_param", "_get_trials",
        "_get_best_trial_id"]:
    setattr(RetryingRDBStorage, _name, _retrying(_name))


class RepairingJournalFileBackend(JournalFileBackend):
    """
    Optuna's journal file, whose records cut mid-line are set aside, not built upon: before each
    append and when it is opened (both under the journal's lock, so no writer is mid-record), a last
    line without its newline, and a line that does not parse but ends in a whole record (a record
    appended to a cut one, by a writer that did not look), lose their cut part to ``<journal>.torn``,
    with a message naming the journal and the line. A line with no whole record in it is an error
    naming both.
    """

    def __init__(self, file_path: str, lock_obj: Any = None) -> None:
        super().__init__(file_path, lock_obj)
        with get_lock_file(self._lock):
            self._set_aside_torn_records(whole_file=True)

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        with get_lock_file(self._lock):
            self._set_aside_torn_records(whole_file=False)
            data = "".join(json.dumps(log, separators=(",", ":")) + "\n" for log in logs)
            with open(self._file_path, "ab") as file:
                file.write(data.encode("utf-8"))
                file.flush()
                os.fsync(file.fileno())

    def read_logs(self, log_number_from: int) -> Any:
        try:
            yield from super().read_logs(log_number_from)
        except ValueError as error:  # json's JSONDecodeError is one
            raise ValueError(f"the Optuna journal {self._file_path} holds a record that does not parse ({error}) after "
                             f"record {log_number_from}: start a worker again to set it aside into {self._file_path}.torn"
                             ) from None

    def _set_aside_torn_records(self, whole_file: bool) -> None:
        with open(self._file_path, "rb") as file:
            if not whole_file:  # before an append: only the last byte, the usual case
                if file.seek(0, os.SEEK_END) == 0 or (file.seek(-1, os.SEEK_END) >= 0 and file.read(1) == b"\n"):
                    return
                file.seek(0)
            data = file.read()
        if not data:
            return
        lines = data.split(b"\n")
        kept, torn = [], []
        for number, line in enumerate(lines[:-1], start=1):
            whole = line if whole_file else None
            if whole_file and not _parses(line):
                start = line.rfind(b'{"op_code":')
                whole = line[start:] if start > 0 and _parses(line[start:]) else None
                if whole is None:
                    raise ValueError(f"the Optuna journal {self._file_path} line {number} is not a record "
                                     f"({line[:80]!r}...): repair or remove that line")
                torn.append((number, line[:start]))
            kept.append(line if whole is None else whole)
        if lines[-1]:
            torn.append((len(lines), lines[-1]))
        if not torn:
            return
        with open(f"{self._file_path}.torn", "ab") as side:
            side.write(b"".join(part + b"\n" for _, part in torn))
            side.flush()
            os.fsync(side.fileno())
        repaired = b"".join(line + b"\n" for line in kept)
        if data.startswith(repaired):  # a cut tail only: the records before stay where they are
            os.truncate(self._file_path, len(repaired))
        else:
            temporary = f"{self._file_path}.repair-{os.getpid()}"
            with open(temporary, "wb") as file:
                file.write(repaired)
                file.flush()
                os.fsync(file.fileno())
            os.replace(temporary, self._file_path)
        self._log_number_offset = {0: 0}
        for number, part in torn:
            print(f"sb3-anq: the Optuna journal {self._file_path} line {number} was cut mid-record (a writer killed "
                  f"mid-line); its {len(part)} bytes are set aside in {self._file_path}.torn and the study goes on",
                  file=sys.stderr)


def _parses(line: bytes) -> bool:
    try:
        return isinstance(json.loads(line), dict)
    except ValueError:
        return False


class HeartbeatJournalStorage(JournalStorage, BaseHeartbeat):
    """
    A journal storage with Optuna's heartbeat protocol: each running trial records, every
    ``heartbeat_interval`` seconds, the time and its worker (host, pid, process start) as the trial
    system attribute ``sb3_anq:heartbeat``.

    A running trial is stale when its worker ran on this host and that process is gone, or when its
    last heartbeat (or its start, before the first one) is older than ``grace_period`` seconds.
    """

    def __init__(self, backend: JournalFileBackend, heartbeat_interval: int, grace_period: int,
                 stale_trial_callback: Callable[[optuna.Study, FrozenTrial], None] | None = None) -> None:
        super().__init__(backend)
        self.heartbeat_interval = heartbeat_interval
        self.grace_period = grace_period
        self.stale_trial_callback = stale_trial_callback

    def record_heartbeat(self, trial_id: int) -> None:
        beat = {"trial_id": trial_id, "time": time.time(), "host": socket.gethostname(), "pid": os.getpid(),
                "start": process_start(os.getpid())}
        try:
            self.set_trial_system_attr(trial_id, HEARTBEAT_KEY, beat)
        except optuna.exceptions.UpdateFinishedTrialError:
            pass  # the trial ended (or another worker failed it as stale) between two heartbeats

    def _get_stale_trial_ids(self, study_id: int) -> list[int]:
        now = time.time()
        stale = []
        for trial in self.get_all_trials(study_id, deepcopy=False, states=(TrialState.RUNNING,)):
            beat = trial.system_attrs.get(HEARTBEAT_KEY)
            if not isinstance(beat, dict) or beat.get("trial_id") != trial._trial_id:
                beat = None  # none yet, or the record a retried trial copied from the one it retries
            here = beat is not None and beat.get("host") == socket.gethostname()
            if here and not process_alive(beat["pid"], beat.get("start")):
                stale.append(trial._trial_id)
                continue
            last = beat["time"] if beat is not None else trial.datetime_start.timestamp()
            if now - last > self.grace_period:
                stale.append(trial._trial_id)
        return stale

    def get_heartbeat_interval(self) -> int:
        return self.heartbeat_interval

    def get_heartbeat_stale_trial_callback(self) -> Callable[[optuna.Study, FrozenTrial], None] | None:
        return self.stale_trial_callback


def process_start(pid: int) -> int | None:
    """The start time of process ``pid`` in clock ticks since boot (Linux), to tell a reused pid apart."""
    try:
        with open(f"/proc/{pid}/stat") as file:
            fields = file.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[19]) if fields[0] not in ("Z", "X") else None  # field 22 of proc(5), after pid and comm


def process_alive(pid: int, start: int | None) -> bool:
    """Whether process ``pid`` (started at ``start``, if known) still runs on this host; zombies do not."""
    if os.path.isdir("/proc"):
        now_start = process_start(pid)
        return now_start is not None and (start is None or now_start == start)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recover_stale_trials(study: optuna.Study, max_total_trials: int | None) -> None:
    """
    Fail the study's stale trials (queueing their retries) before the zoo counts finished and
    running trials against ``--max-total-trials``. When running trials alone make the study look
    full, wait up to the grace period for them to send a heartbeat or to go stale.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)
        if max_total_trials is None:
            return
        interval, grace = heartbeat_settings()
        counted = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
        deadline = time.monotonic() + grace + interval
        announced = False
        while time.monotonic() < deadline:
            running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
            if not running or len(study.get_trials(deepcopy=False, states=counted)) < max_total_trials:
                return
            if not announced:
                print(f"{len(running)} running trial(s) fill the study to --max-total-trials {max_total_trials}: "
                      f"waiting up to {grace + interval} s to see whether their workers are alive (heartbeat)",
                      file=sys.stderr)
                announced = True
            time.sleep(min(interval, 2.0))
            optuna.storages.fail_stale_trials(study)


def optimize_with_heartbeat(manager: Any, original: Callable[[Any], None]) -> None:
    """
    Run the zoo's ``hyperparameters_optimization`` with :func:`make_storage`'s storage in place of
    the one it opens, and :func:`recover_stale_trials` right after it opens the study.
    """
    storage = make_storage(manager.storage)
    zoo_create_study = optuna.create_study

    def create_study(*args: Any, **kwargs: Any) -> optuna.Study:
        kwargs["storage"] = storage
        study = zoo_create_study(*args, **kwargs)
        recover_stale_trials(study, manager.max_total_trials)
        return study

    import rl_zoo3.exp_manager

    zoo_callback = rl_zoo3.exp_manager.MaxTrialsCallback
    optuna.create_study = create_study  # the zoo calls optuna.create_study once, in this call
    rl_zoo3.exp_manager.MaxTrialsCallback = MaxTrialsWithHeartbeat
    try:
        original(manager)
    except UnboundLocalError as error:  # Optuna's, where the storage failed as a trial ended: say why instead
        context = error.__context__
        while context is not None and not isinstance(context, StorageUnavailableError):
            context = context.__context__
        if context is None:
            raise
        raise context from None
    finally:
        optuna.create_study = zoo_create_study
        rl_zoo3.exp_manager.MaxTrialsCallback = zoo_callback


class MaxTrialsWithHeartbeat(optuna.study.MaxTrialsCallback):
    """
    The zoo's stop at ``--max-total-trials``, which counts RUNNING trials, once their workers are
    known alive: when running trials are what fills the study, the stale ones among them (a killed
    worker's, inside its grace period at first) are waited for and failed (``recover_stale_trials``),
    and their retries run before the worker stops.
    """

    def __call__(self, study: optuna.Study, trial: FrozenTrial) -> None:
        recover_stale_trials(study, self._n_trials)
        super().__call__(study, trial)
