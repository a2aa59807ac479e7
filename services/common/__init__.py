"""What every service shares: wire format, key space, zenoh helpers, structured logs, the runner.

How to use it in a service (``services/<name>/__main__.py``)::

    from ..common.options import add_options, from_args
    from ..common.service import ServiceContext, run_service

    @dataclass(frozen=True)
    class MyConfig:
        epochs: int = 100
        '''Training epochs.'''                              # --epochs, its help and default

    class MyService:                                        # one small method per concern
        def __init__(self, ctx: ServiceContext):
            self.ctx, k = ctx, ctx.bus.keys                 # keys.Keys(session): every key expression
            self.pub = ctx.bus.publisher(k.feature_progress("laptop"), "training-progress")  # BLOCK
            ctx.bus.subscribe(k.traces_pattern, "trace", self.on_trace)  # bad ones counted, not delivered
            ctx.bus.serve(k.status("x"), handler)           # queryable: handler(key, params) -> [bytes]

        def run(self) -> int:
            self.ctx.ready()                                # liveliness token: others' wait_for returns
            while self.ctx.sleep(0.1):                      # False once SIGINT/SIGTERM arrived
                self.pub.put({"name": "laptop", "phase": "collecting"})
                self.ctx.counters.inc("my.counter"); self.ctx.info["n"] = 3  # both in status messages
                self.ctx.log.info("event-name", detail=1)   # JSON line: ts, service, session, event, ...
                if self.ctx.viz: self.ctx.viz.log_event("...")  # Rerun unless --rerun off
            return 0

    def main(argv=None) -> int:
        return run_service("name", argv, description="...", add_arguments=lambda p: add_options(p, MyConfig),
                           configure=lambda args: from_args(MyConfig, args), body=lambda ctx: MyService(ctx).run())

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
* :mod:`options` — ``add_options``/``from_args``: a config dataclass's fields as CLI options
  (``--kebab-case``, typed, default and help stated once); errors name the flag (``ConfigError``).
* :mod:`supervisor` — ``ServiceProcess``/``ServiceGroup`` (start, wait for, stop, kill service
  processes: ``ferl up``, scenarios, tests), ``wait_up``, ``RouterProcess``, ``Collector``, ``wait_until``.
* :mod:`service` — ``run_service``: common CLI options (``--session --mode --listen --connect
  --rerun save|connect|off --recordings --wait-for ...``), SIGINT/SIGTERM, status heartbeat on
  ``ferl/<session>/status/<service>`` (also queryable), ``config.json`` in the session folder,
  exit code 2 with ``<prog>: error: ...`` on bad configuration.
* ``viz`` / ``rrd`` — Rerun helpers (engineer viz).
"""
