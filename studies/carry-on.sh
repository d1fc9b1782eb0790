#!/usr/bin/env bash
# Carry the repository's studies on, on this machine: the bundles under studies/ loaded into a
# live store outside the work tree, the service over it saving them back as it runs, the SAC
# runs trained ahead of their sweeps, and (with --commit) the bundles committed as they change.
#
#   studies/carry-on.sh start [--cpus N] [--commit]   load what the store lacks, start it all
#   studies/carry-on.sh status                        runs done and left, the SAC runs' steps, what runs
#   studies/carry-on.sh stop                          SIGTERM it all (runs given back, last saves), pack, docs
#
# Run from the checkout whose studies/ the service saves into ($STUDY_ROOT names another). The store is $HIGOC_STORE
# (default $HOME/higoc-store: higoc.db, artifacts/), logs and pids under it. Each job runs in a
# session of its own whose autogroup gets $STUDY_NICE (default 10), so work done by hand on the
# machine (tests, builds) comes first and the studies take what is left (studies/README.md).
# The code the jobs run is $STUDY_CODE (default: this checkout): point it at a clone of its own
# to keep editing this one while they run (a Ray worker started later imports the code anew).
set -euo pipefail

ROOT="${STUDY_ROOT:-$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)}"  # whose studies/ and docs/
STORE="${HIGOC_STORE:-$HOME/higoc-store}"
CODE="${STUDY_CODE:-$ROOT}"
NICE="${STUDY_NICE:-10}"
PORT="${STUDY_PORT:-8765}"
SAVE_EVERY="${STUDY_SAVE_EVERY:-1200}"
COMMIT_EVERY="${STUDY_COMMIT_EVERY:-2400}"
# a SAC run in training is packed less often: each pack is a new file of 10-30 MB in the history
PACK_EVERY="${STUDY_PACK_EVERY:-7200}"
# the SAC runs trained ahead of the sweeps that need them (configs under the checkout)
# (a finished run's job ends at once: the first ant is done; the second walks chained goals and prices its flips)
TRAIN_AHEAD="${STUDY_TRAIN_AHEAD-examples/behaviour/ant-goal-sac.json examples/behaviour/ant-goal-sac-chained.json}"  # set empty for none
HIGOC="$CODE/.venv/bin/higoc"
PY="$CODE/.venv/bin/python"

export HIGOC_DATABASE_URL="sqlite:///$STORE/higoc.db" HIGOC_ARTIFACTS="$STORE/artifacts"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 RAY_worker_niceness=0 RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0
export SDL_VIDEODRIVER=dummy MUJOCO_GL=egl PYTHONUNBUFFERED=1 HIGOC_URL="http://127.0.0.1:$PORT"
mkdir -p "$STORE/logs" "$STORE/pids"

# the bundles, in the order of their sweeps' ids: loaded so into an empty store they keep their
# ids, which the service's saves match them by
bundles() {
  "$PY" - "$ROOT"/studies/*/manifest.json <<'PY'
import json, os, sys
found = [(min((int(s["id"]) for s in json.load(open(m))["sweeps"]), default=0), os.path.dirname(m)) for m in sys.argv[1:] if os.path.isfile(m)]
print("\n".join(d for _, d in sorted(found)))
PY
}

alive() { [ -f "$STORE/pids/$1" ] && kill -0 "$(cat "$STORE/pids/$1")" 2>/dev/null; }

# launch NAME CMD...: in $CODE, in a session of its own whose autogroup gets $NICE, pid in pids/NAME
launch() {
  local name=$1; shift
  if alive "$name"; then echo "$name: running already (pid $(cat "$STORE/pids/$name"))"; return; fi
  setsid nohup bash -c 'cd "$1" && shift && { echo "'"$NICE"'" > /proc/self/autogroup; } 2>/dev/null; exec nice -n "'"$NICE"'" "$@"' \
    "$name" "$CODE" "$@" >> "$STORE/logs/$name.log" 2>&1 < /dev/null &
  echo $! > "$STORE/pids/$name"
  echo "$name: started (pid $!, log $STORE/logs/$name.log)"
}

# --save DIR=IDS for every bundle: the store's ids of the bundle's sweeps, matched by name and
# creation time (a fresh store numbers them as it loads them)
save_options() {
  "$PY" - "$STORE/higoc.db" $(bundles) <<'PY'
import json, sqlite3, sys
db = sqlite3.connect(sys.argv[1])
for bundle in sys.argv[2:]:
    sweeps = json.load(open(f"{bundle}/manifest.json"))["sweeps"]
    ids = []
    for sw in sweeps:
        row = db.execute("select id from sweeps where name = ? order by id", (sw["name"],)).fetchall()
        if not row:
            sys.exit(f"{bundle}: sweep {sw['name']!r} is not in the store: load the bundle first")
        ids.append(str(row[0][0]) if len(row) == 1 else str(next(r[0] for r in row if r[0] == sw["id"])))
    print(f"--save {bundle}={','.join(ids)}", end=" ")
PY
}

start() {
  local cpus=1 commit=0
  while [ $# -gt 0 ]; do
    case "$1" in
      --cpus) cpus=$2; shift 2 ;;
      --commit) commit=1; shift ;;
      *) echo "start: unknown option $1 (--cpus N, --commit)" >&2; exit 2 ;;
    esac
  done
  [ -x "$HIGOC" ] || { echo "no $HIGOC: run make venv in $CODE first" >&2; exit 1; }
  "$HIGOC" db upgrade >/dev/null
  for b in $(bundles); do "$HIGOC" study load "$b" | grep -E "^(loaded|nothing added|added|queued)" || true; done
  # the SAC runs trained ahead: checkpoints of runs in training, and finished runs no bundle
  # carries yet (a bundle's own travel with it and are rebuilt where used)
  packed=$(ls "$ROOT"/studies/behaviour/*.packed.pt 2>/dev/null || true)
  [ -z "$packed" ] || "$HIGOC" behaviour unpack $packed --artifacts "$HIGOC_ARTIFACTS"
  launch serve "$HIGOC" serve --port "$PORT" --num-cpus "$cpus" --save-every "$SAVE_EVERY" $(save_options)
  for cfg in $TRAIN_AHEAD; do
    launch "sac-$(basename "$cfg" .json)" "$HIGOC" behaviour train "$ROOT/$cfg" --artifacts "$HIGOC_ARTIFACTS" --no-progress
  done
  if [ "$commit" = 1 ]; then launch autosave "$0" autosave; fi
}

# the store's sweeps, runs by status (--short: "name done/total; ..." for a commit message)
counts() {
  "$PY" - "$STORE/higoc.db" "${1:-}" <<'PY'
import sqlite3, sys
db = sqlite3.connect(sys.argv[1])
lines = []
for sid, name in db.execute("select id, name from sweeps order by id"):
    by = dict(db.execute("select status, count(*) from runs where sweep_id = ? group by status", (sid,)).fetchall())
    done, total = by.get("succeeded", 0), sum(by.values())
    rest = ", ".join(f"{k} {v}" for k, v in sorted(by.items()) if k != "succeeded")
    lines.append(f"{name} {done}/{total}" if sys.argv[2] == "--short" else f"sweep {sid} {name}: {done} of {total} succeeded; {rest}")
print("; ".join(lines) if sys.argv[2] == "--short" else "\n".join(lines))
PY
}

status() {
  counts
  for p in "$HIGOC_ARTIFACTS"/behaviour/*.progress.json; do
    [ -f "$p" ] && echo "SAC $(basename "$p" .pt.progress.json): $(cat "$p")"
  done
  for f in "$STORE"/pids/*; do
    [ -f "$f" ] || continue
    n=$(basename "$f"); if alive "$n"; then echo "$n: running (pid $(cat "$f"))"; else echo "$n: not running"; fi
  done
}

pack() {
  for cfg in $TRAIN_AHEAD; do
    "$HIGOC" behaviour pack "$ROOT/$cfg" --artifacts "$HIGOC_ARTIFACTS" --out "$ROOT/studies/behaviour" || true
  done
}

# every $COMMIT_EVERY s: the page printed from the bundles the service saved, both committed (only
# studies/ and docs/results.md, whatever else the work tree holds); every $PACK_EVERY s the SAC
# runs in training packed too (stop packs them whenever it runs)
autosave() {
  cd "$ROOT"
  local packed_at=$SECONDS
  while true; do
    sleep "$COMMIT_EVERY"
    date -u
    if [ $((SECONDS - packed_at)) -ge "$PACK_EVERY" ]; then pack; packed_at=$SECONDS; fi
    for _ in 1 2 3; do
      git add studies
      "$HIGOC" study docs docs/results.md
      if git diff --quiet -- studies; then  # the service did not save under the page meanwhile
        git add docs/results.md
        git commit -q -m "studies: saved mid-study ($(counts --short)), docs/results.md printed from the bundles" \
          -- studies docs/results.md && break
      fi
      sleep 20
    done
  done
}

stop() {
  for n in autosave serve $(for cfg in $TRAIN_AHEAD; do echo "sac-$(basename "$cfg" .json)"; done); do
    if alive "$n"; then kill -TERM "$(cat "$STORE/pids/$n")"; echo "$n: SIGTERM"; fi
  done
  for _ in $(seq 1 120); do
    busy=0
    for f in "$STORE"/pids/*; do [ -f "$f" ] && alive "$(basename "$f")" && busy=1; done
    [ "$busy" = 0 ] && break
    sleep 1
  done
  pack
  if [ -f "$ROOT/docs/results.md" ]; then (cd "$ROOT" && "$HIGOC" study docs docs/results.md); fi
  echo "stopped; commit studies/ and docs/results.md to keep them"
}

case "${1:-}" in
  start) shift; start "$@" ;;
  status) status ;;
  stop) stop ;;
  autosave) autosave ;;
  *) sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; exit 2 ;;
esac
