#!/usr/bin/env bash
# The walk-through of docs/service.md (the test suite runs it against a real server).
# Start a USS on a synthetic 4 x 4 grid of 40 m blocks, in an empty directory:
#   skylanes serve grid:4x4:40 --db sqlite:///uss.db
# then, from another shell in the same directory:  bash walkthrough.sh
set -euo pipefail
USS=${USS:-http://127.0.0.1:8000}
DB=${SKYLANES_DB_URL:-sqlite:///uss.db}
JSON='content-type: application/json'
OUT=$(mktemp)
trap 'rm -f "$OUT"' EXIT

# call ARGS...: curl, printing the answer's body, then its status on a line of its own
call() {
    status=$(curl -s -o "$OUT" -w '%{http_code}' "$@")
    cat "$OUT"
    printf '\nHTTP %s\n' "$status"
}
# field PATH: a field of the last answer, e.g. field '["id"]'
field() { python3 -c "import json, sys; print(json.load(open(sys.argv[1]))$1)" "$OUT"; }

# two operators and an authority, each with its API key (printed once; only its hash
# is stored)
skylanes operators add acme-drones --db "$DB" --json > "$OUT"
ACME="Authorization: Bearer $(field '["api_key"]')"
skylanes operators add other-drones --db "$DB" --json > "$OUT"
OTHER="Authorization: Bearer $(field '["api_key"]')"
skylanes operators add city-watch --role authority --db "$DB" --json > "$OUT"
WATCH="Authorization: Bearer $(field '["api_key"]')"

# the present step (with a key; without one, /healthz says only that the USS is up)
call "$USS/healthz" -H "$ACME"
NOW=$(field '["now"]["step"]')

# plan waypoint groups: one vertex of each group, in order, within 200 steps of flight
call -X POST "$USS/v1/operations" -H "$ACME" -H "$JSON" -d '{
    "waypoint_groups": [[0, 4], [15]], "earliest_departure": '$((NOW + 10))',
    "constraints": [{"type": "max_flight", "start": 0, "end": 1, "steps": 200}]}'
PLANNED=$(field '["id"]')

# propose a path (VALIDATE_PATH): a unit vertex per step from the departure
DEPARTURE=$((NOW + 60))
call -X POST "$USS/v1/operations" -H "$ACME" -H "$JSON" -d '{"path": {
    "departure": '$DEPARTURE', "vertices": [0, 16, 17, 18, 1, 19, 20, 21, 2, 22, 23, 24, 3]}}'
FLIGHT=$(field '["id"]')
# the other operator flies the same street head-on at the same time: rejected
call -X POST "$USS/v1/operations" -H "$OTHER" -H "$JSON" -d '{"path": {
    "departure": '$DEPARTURE', "vertices": [3, 24, 23, 22, 2, 21, 20, 19, 1, 18, 17, 16, 0]}}'

# read: the operator's own operations only
call "$USS/v1/operations/$FLIGHT" -H "$ACME"
call "$USS/v1/operations/$FLIGHT" -H "$OTHER"
# list: by state, and flying between two steps (or ISO 8601 instants); summaries
call "$USS/v1/operations?state=accepted&from=$NOW&to=$((NOW + 600))" -H "$ACME"

# change state: take off, then end it (PATCH "ended" or DELETE) before its departure
call -X PATCH "$USS/v1/operations/$FLIGHT" -H "$ACME" -H "$JSON" -d '{"state": "activated"}'
call -X DELETE "$USS/v1/operations/$FLIGHT" -H "$ACME"
call "$USS/v1/operations/$FLIGHT/events" -H "$ACME"
# the head-on path is free now
call -X POST "$USS/v1/operations" -H "$OTHER" -H "$JSON" -d '{"path": {
    "departure": '$DEPARTURE', "vertices": [3, 24, 23, 22, 2, 21, 20, 19, 1, 18, 17, 16, 0]}}'

# a delivery: the paper's four cases in order, the first that fits is approved
call -X POST "$USS/v1/deliveries" -H "$ACME" -H "$JSON" -d '{
    "client": 15, "start_warehouses": [0], "final_warehouses": [0, 3],
    "earliest_departure": '$((NOW + 120))',
    "max_time_client": 300, "max_time_wf": 600, "battery": 1000}'

# an operator sees how many operations use each street per minute (not who, nor where
# one drone goes)
call "$USS/v1/airspace/occupancy?from=$DEPARTURE&to=$((DEPARTURE + 59))" -H "$ACME"
# an authority sees the resources in use at each step, and the metrics
call "$USS/v1/airspace/occupancy?from=$DEPARTURE&to=$((DEPARTURE + 2))&view=resources" \
    -H "$WATCH"
curl -s "$USS/metrics" -H "$WATCH" | grep -E '^skylanes_(approvals|rejections)_total'

# in flight: replan the planned flight from its plan (nothing blocks it: unchanged),
# its numbered versions, its drone's reported positions
call -X POST "$USS/v1/operations/$PLANNED/replan" -H "$ACME"
call "$USS/v1/operations/$PLANNED/versions" -H "$ACME"
call -X POST "$USS/v1/operations/$PLANNED/telemetry" -H "$ACME" -H "$JSON" -d '{
    "positions": [{"time": '$NOW', "lon": 24.9384, "lat": 60.1699, "altitude_m": 0}]}'
call "$USS/v1/operations/$PLANNED/telemetry" -H "$ACME"
# the operator's event stream (Server-Sent Events): here what is stored, then its end
call -N "$USS/v1/events?wait=0" -H "$ACME"

# refusals that say why: no key, another auth scheme, a body curl -d sends as a form
call -X POST "$USS/v1/operations" -d '{"waypoint_groups": [[0], [15]]}'
call "$USS/v1/operations" -H "Authorization: Basic YWNtZTpzZWNyZXQ="
call -X POST "$USS/v1/operations" -H "$ACME" -d '{"waypoint_groups": [[0], [15]]}'
