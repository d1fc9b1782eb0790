"""Studies saved while they run: `higoc serve` / `higoc dispatcher` with ``--save DIR=ID[,ID...]``
(repeatable: one bundle each).

A study of many hours on a machine that stops (a SLURM time limit, a preempted instance, a
machine shut down without warning) keeps its store only as long as the machine keeps its disk.
The saver writes each bundle's sweeps (service.study.save_study, what `higoc study save`
writes) every ``every_s`` seconds while the dispatcher works, and once more when it stops, after
its runs were given back, so a fresh machine carries on with `higoc study load DIR` from at most
one interval ago (the stages themselves resume from their own checkpoints, which the bundle
carries).

A save never replaces a bundle that the store has not caught up with (``keep_progress``): a
service started on a fresh store without loading the bundle first refuses at its start, naming
the command, instead of overwriting a day of results with an empty study. A save that fails
later (a full disk, say) is logged and tried again at the next interval; the dispatcher never
stops for it.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from service.store import make_engine
from service.study import SavedStudy, StudyError, save_study

log = logging.getLogger("higoc.study")


@dataclass(frozen=True)
class Bundle:
    """One bundle of --save: its folder and the sweeps it holds."""

    out: Path
    sweeps: tuple[int, ...]


@dataclass(frozen=True)
class SaveSettings:
    """Where and how often running studies are saved (the commands' --save options)."""

    bundles: tuple[Bundle, ...]
    every_s: float = 1800.0

    @classmethod
    def of(cls, specs: Sequence[str] | None, every_s: float) -> SaveSettings | None:
        """The settings of ``--save DIR=ID[,ID...]`` options, None without any; ValueError
        naming the option and the rule where one does not parse."""
        if not specs:
            return None
        if every_s <= 0:
            raise ValueError("--save-every: must be a positive number of seconds")
        bundles: list[Bundle] = []
        for spec in specs:
            folder, sep, ids = spec.rpartition("=")
            try:
                sweeps = tuple(sorted({int(i) for i in ids.split(",")})) if sep and folder else ()
            except ValueError:
                sweeps = ()
            if not sweeps or any(i < 1 for i in sweeps):
                raise ValueError(
                    f"--save: {spec!r} is not DIR=ID[,ID...] (a bundle folder and the ids of the sweeps it "
                    "holds, e.g. studies/table1=16,17)"
                )
            bundles.append(Bundle(Path(folder), sweeps))
        outs = [b.out.resolve() for b in bundles]
        if len(set(outs)) != len(outs):
            raise ValueError("--save: each bundle folder once (name all its sweeps after one '=')")
        return cls(tuple(bundles), float(every_s))


class StudySaver:
    """Saves each bundle's sweeps of the store at ``database_url`` to its folder."""

    def __init__(self, database_url: str, artifacts: Path, settings: SaveSettings) -> None:
        self.settings = settings
        self.artifacts = Path(artifacts)
        self._engine = make_engine(database_url)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.saves = 0  # bundles written

    def save(self) -> list[SavedStudy]:
        """One save of every bundle now; StudyError where the store has no such sweep or a
        bundle there is ahead of it."""
        saved = []
        for b in self.settings.bundles:
            one = save_study(self._engine, self.artifacts, b.out, b.sweeps, force=True, keep_progress=True)
            log.info(
                "saved sweeps %s to %s: %d runs, %d results, %.1f MB",
                ", ".join(map(str, one.sweeps)),
                one.path,
                one.rows.get("runs", 0),
                one.rows.get("results", 0),
                one.total_bytes / 1e6,
            )
            saved.append(one)
        self.saves += 1
        return saved

    def _save_logged(self) -> None:
        try:
            self.save()
        except Exception as exc:  # the dispatcher goes on; the next interval tries again
            log.error("saving the studies failed: %s", exc)

    def start(self) -> None:
        """A first save now (raising where it cannot be made: the service then does not start),
        then one every ``every_s`` seconds on a thread until ``stop``."""
        self.save()

        def loop() -> None:
            while not self._stop.wait(self.settings.every_s):
                self._save_logged()

        self._thread = threading.Thread(target=loop, name="study-saver", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """End the interval saves and save once more (the dispatcher has given its runs back)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=600)
        self._save_logged()
        self._engine.dispose()


def start_saver(database_url: str, artifacts: Path, settings: SaveSettings | None) -> StudySaver | None:
    """A started StudySaver, or None without settings; ValueError (naming --save) where its
    first save cannot be made."""
    if settings is None:
        return None
    saver = StudySaver(database_url, artifacts, settings)
    try:
        saver.start()
    except StudyError as exc:
        saver._engine.dispose()
        raise ValueError(f"--save: {exc}") from None
    return saver
