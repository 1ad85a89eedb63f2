"""Service settings: read from ``SKYLANES_*`` environment variables or given explicitly.

Only the CLI and the service read the environment; everything below the service takes the
frozen values it is handed.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["DEFAULT_DB_URL", "ServiceSettings"]

DEFAULT_DB_URL = "sqlite:///skylanes.db"


class ServiceSettings(BaseSettings):
    """What the USS serves and how.

    Every field can be set by the environment variable ``SKYLANES_<FIELD>`` (for example
    ``SKYLANES_DB_URL``); ``skylanes serve`` sets them from its options.
    """

    model_config = SettingsConfigDict(env_prefix="SKYLANES_", frozen=True, extra="ignore")

    map: str = Field("helsinki", description="map source (as for `skylanes graph-stats`)")
    d: float = Field(10.0, gt=0, description="safety distance and unit-edge length, metres")
    crop: bool = Field(default=False, description="crop the map to its recorded bounds")
    db_url: str = Field(DEFAULT_DB_URL, description="SQLAlchemy database URL")
    hover: Literal["free", "reserved"] = "reserved"
    semantics: Literal["paper", "skylanes"] = Field(
        "skylanes", description="paper: take off at t_s; skylanes: may wait on the ground"
    )
    step_seconds: float = Field(1.0, ge=0.01, le=3600, description="length of a time step")
    default_horizon_steps: int = Field(3600, ge=1, description="search horizon by default")
    clocks: Literal["greedy", "certified", "pareto"] = Field(
        "greedy",
        description=(
            "max_flight clocks of the fast planner: greedy (the paper's, for latency), "
            "certified (exact: searched again with Pareto labels when the greedy answer is "
            "not proven) or pareto (exact); see skylanes.planners"
        ),
    )
    max_horizon_steps: int = Field(
        86_400, ge=1, description="longest horizon a request may ask for (horizon_steps)"
    )
    max_lead_steps: int = Field(7 * 86_400, ge=1, description="how far ahead one may plan")
    max_body_bytes: int = Field(1 << 20, ge=1024)
    header_timeout_seconds: float = Field(
        10.0, gt=0, le=3600, description="time a client has to send a request's headers"
    )
    body_timeout_seconds: float = Field(
        30.0, gt=0, le=3600, description="time a client has to send a request's whole body"
    )
    keep_alive_seconds: int = Field(
        5, ge=1, le=3600, description="an idle kept-alive connection is closed after this"
    )
    max_connections: int = Field(
        512, ge=1, description="connections served at once (more are answered 503)"
    )
    metrics: Literal["key", "public", "off"] = Field(
        "key",
        description=(
            "GET /metrics on the API's listener: key (an authority's or an admin's key), "
            "public (no key), off (404; see metrics_port)"
        ),
    )
    metrics_port: int | None = Field(
        None, ge=1, le=65535, description="also serve the metrics, keyless, on this port"
    )
    metrics_host: str = Field(
        "127.0.0.1", description="address of the metrics listener (metrics_port)"
    )
    max_list_bytes: int = Field(
        1 << 20, ge=1024, description="bytes of operations in one page of a listing"
    )
    max_occupancy_steps: int = Field(3600, ge=1, description="longest occupancy window")
    occupancy_min_interval: int = Field(
        60,
        ge=1,
        le=3600,
        description="shortest interval of the street counts an operator may ask for, steps",
    )
    occupancy_page_entries: int = Field(
        50_000, ge=100, le=10_000_000, description="numbers in one page of occupancy"
    )
    worker_threads: int = Field(8, ge=1, le=256, description="threads serving requests")
    planning_threads: int = Field(
        2,
        ge=1,
        le=64,
        description="waypoint-group requests planned at once (allocation stays serialized)",
    )
    max_live_operations_per_operator: int = Field(
        20_000,
        ge=1,
        description="operations one operator may hold at once (accepted or activated, "
        "not landed); past it, requests for more get 429",
    )
    operator_requests_per_second: float = Field(
        1000.0, gt=0, description="requests per second one operator may send, sustained"
    )
    operator_burst: int = Field(
        2000, ge=1, description="requests one operator may send at once, above that rate"
    )
    planning_queue: int = Field(
        64,
        ge=0,
        le=100_000,
        description=(
            "waypoint-group and delivery requests that may wait for a planner slot (in the "
            "event loop, holding no thread); one more is refused: 503 with Retry-After"
        ),
    )
    retry_after_seconds: int = Field(
        1, ge=1, le=3600, description="Retry-After of a 503 for want of a planner slot"
    )
    max_search_labels: int = Field(
        1_000_000,
        ge=1,
        le=100_000_000,
        description=(
            "labels all the searches of one request may make together (its CPU budget); "
            "a search that spends them without an answer is refused (422, work_budget)"
        ),
    )
    replan_lead_steps: int = Field(
        3,
        ge=1,
        le=10,
        description=(
            "steps a replan's answer needs to reach the drone: it keeps its plan up to "
            "now + this, and only what follows is planned again"
        ),
    )
    replan_hold_steps: int = Field(
        30,
        ge=0,
        le=3600,
        description="the most steps a drone that can reach nothing holds its hover point",
    )
    conformance_m: float | None = Field(
        None,
        gt=0,
        le=10_000,
        description=(
            "metres a reported position may lie from the plan's at its instant before the "
            "drone is nonconforming and replanned from where it is (default d / 4: two "
            "conforming drones stay at least d / 2 apart)"
        ),
    )
    comm_loss_s: float = Field(
        5.0,
        gt=0,
        le=3600,
        description=(
            "seconds a flying drone may go unheard before it is nonconforming and holds "
            "(its plan stays reserved until then)"
        ),
    )
    sync_poll_s: float = Field(
        0.5,
        gt=0,
        le=60,
        description=(
            "with PostgreSQL (several servers on one database): how often a server looks "
            "at the shared log of changes when it hears of none (changes of the others "
            "are announced and applied at once)"
        ),
    )
    max_lag_s: float = Field(
        5.0,
        gt=0,
        le=3600,
        description=(
            "with PostgreSQL: a server whose airspace has not been known to hold every "
            "committed change for this long approves nothing (503) until it catches up"
        ),
    )
    monitor_seconds: float = Field(
        0.5,
        ge=0,
        le=60,
        description=(
            "how often the USS looks for silent drones and retries holding ones (0: never "
            "by itself)"
        ),
    )
    telemetry_per_second: float = Field(
        5.0,
        gt=0,
        le=1000,
        description="telemetry posts one operation may send per second, sustained (then 429)",
    )
    telemetry_burst: int = Field(
        5, ge=1, le=10_000, description="telemetry posts one operation may send at once"
    )
    events_stream_seconds: float = Field(
        300.0,
        gt=0,
        le=86_400,
        description=(
            "an event stream (GET /v1/events) ends after this; the client reconnects with "
            "Last-Event-ID and misses nothing"
        ),
    )
    max_search_mib: int = Field(
        256,
        ge=1,
        le=1 << 20,
        description=(
            "MiB one search may hold (label table while it doubles, queue, bounds); a "
            "request whose search cannot fit is refused before it starts (422)"
        ),
    )
    # -- ASTM F3548 (docs/f3548.md) -----------------------------------------------------
    uss_manager: str = Field(
        "skylanes",
        min_length=1,
        max_length=128,
        description="this USS's name in F3548 intents (their manager; it names their ids)",
    )
    uss_base_url: str = Field(
        "http://localhost:8000",
        pattern=r"^https?://[^/\s]+(/[^\s]*[^/\s])?$",
        description="the base URL of this USS's /uss/v1 API, as peers reach it (no final /)",
    )
    altitude_offset_m: float = Field(
        0.0,
        ge=-10_000,
        le=10_000,
        description="WGS84 height of the flight graph's z = 0, metres (altitudes in intents)",
    )
    uss_audience: str | None = Field(
        None,
        min_length=1,
        description="the audience peers' tokens must name (default: uss_base_url's host)",
    )
    uss_public_key: str | None = Field(
        None, description="PEM file of the RSA public key that signs peers' tokens"
    )
    uss_jwks: str | None = Field(
        None, description="JWKS file of the RSA public keys that sign peers' tokens"
    )
    uss_issuer: str | None = Field(
        None, description="the issuer peers' tokens must name (default: any)"
    )
    # -- a DSS (docs/f3548.md#pointing-skylanes-at-a-dss) ---------------------------------
    dss_base_url: str | None = Field(
        None,
        pattern=r"^https?://[^/\s]+(/[^\s]*[^/\s])?$",
        description="the DSS's base URL (its /dss/v1 API below it); none: no DSS",
    )
    dss_auth: Literal["oauth", "dummy_oauth", "private_key", "static"] = Field(
        "oauth",
        description=(
            "how this USS gets access tokens for the DSS and its peers: oauth (client "
            "credentials from dss_token_url), dummy_oauth (InterUSS's dummy OAuth at "
            "dss_token_url), private_key (signed here with dss_private_key) or static "
            "(dss_token)"
        ),
    )
    dss_token_url: str | None = Field(
        None, description="the token endpoint of the authorization server (oauth, dummy_oauth)"
    )
    dss_client_id: str | None = Field(None, description="this USS's OAuth client id (oauth)")
    dss_client_secret: str | None = Field(
        None, description="this USS's OAuth client secret (oauth)"
    )
    dss_private_key: str | None = Field(
        None, description="PEM file of the RSA private key that signs our tokens (private_key)"
    )
    dss_token: str | None = Field(
        None, description="one bearer token for every call (static; for tests and trials)"
    )
    dss_subject: str | None = Field(
        None,
        min_length=1,
        description=(
            "this USS's identity at the DSS (the `sub` of its tokens, the DSS's `manager` "
            "of its references); by default uss_manager"
        ),
    )
    dss_timeout_seconds: float = Field(
        5.0, gt=0, le=120, description="a call to the DSS or a peer fails after this"
    )
    dss_local_only: bool = Field(
        default=False,
        description=(
            "when the DSS cannot be reached at approval, approve locally (registered once "
            "it answers) instead of refusing with 503"
        ),
    )
