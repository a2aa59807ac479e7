"""What every service shares: wire format, key space, zenoh helpers, structured logs, the runner.

How to use it in a service (``services/<name>/__main__.py``)::

    from . import keys, messages
    from .service import ServiceContext, run_service

    def body(ctx: ServiceContext) -> int:
        k = ctx.bus.keys                                    # keys.Keys(session): every key expression
        pub = ctx.bus.publisher(k.feature_progress("laptop"), "training-progress")   # BLOCK, reliable
        ctx.bus.subscribe(k.traces_pattern, "trace", lambda msg, key: inbox.put(msg))  # bad ones counted
        ctx.bus.serve(k.status("x"), handler)               # queryable: handler(key, params) -> [bytes]
        ctx.ready()                                         # liveliness token: others' wait_for returns
        while ctx.sleep(0.1):                               # False once SIGINT/SIGTERM arrived
            pub.put({"name": "laptop", "phase": "collecting"})
            ctx.counters.inc("my.counter"); ctx.info["n"] = 3  # both appear in status messages
            ctx.log.info("event-name", detail=1)            # JSON line: ts, service, session, event, ...
            if ctx.viz: ctx.viz.log_event("...")            # Rerun (services.common.viz) unless --rerun off
        return 0

    def main(argv=None) -> int:
        return run_service("name", argv, description="...", add_arguments=..., configure=..., body=body)

* :mod:`codec` — ``encode(schema, fields, arrays) -> bytes`` / ``decode(payload, expect) -> Message``;
  header JSON (schema name + version) + little-endian array buffers; schemas in ``schemas/*.json``;
  bad input raises ``CodecError`` with a ``reason`` (``malformed``, ``version``, ``schema``, ...).
* :mod:`messages` — ferl objects <-> messages: ``encode_state``/``sample``/``state_vector``,
  ``encode_command``/``command``, ``encode_trace``/``trace`` (-> ``FeatureTrace``).
* :mod:`keys` — ``Keys(session)``: ``sim_state``, ``sim_cmd``, ``capture_cmd``, ``capture_ack``,
  ``trace(id)``, ``traces_pattern``, ``capture_traces`` (queryable), ``feature_model(name)``,
  ``feature_progress(name)``, ``feature_cmd(name)``, ``feature_ack(name)``, ``status(service)``,
  ``alive(service, instance)``; ``KEY_TABLE`` documents them all.
* :mod:`bus` — ``BusConfig(mode, listen, connect)`` (peer by default, multicast scouting off),
  ``Bus`` (``publisher``, ``put``, ``subscribe``, ``serve``, ``query``, ``announce``, ``wait_for``,
  ``alive``, ``close``), ``loopback_endpoint()`` for tests.
* :mod:`log` — ``Logger(service, session).event(name, **fields)``; ``read_log(path)``.
* :mod:`service` — ``run_service``: common CLI options (``--session --mode --listen --connect
  --rerun save|connect|off --recordings --wait-for ...``), SIGINT/SIGTERM, status heartbeat on
  ``ferl/<session>/status/<service>`` (also queryable), ``config.json`` in the session folder,
  exit code 2 with ``<prog>: error: ...`` on bad configuration.
* ``viz`` / ``rrd`` — Rerun helpers (engineer viz).
"""
