"""What `rmuscle serve` puts together: the model, its packs (given, or a pack directory), the
ratios each is served at, the recorder (`--record`) and the learner (`--learn`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from runtime.errors import BadInputError


@dataclass
class ServeOptions:
    model: str | None = None  # None: the model that built the packs (embedded without one)
    config: str | None = None
    tokenizer: Path | None = None
    packs: list[str] = field(default_factory=list)
    pack_dir: Path | None = None
    preset: str | None = None  # None: each pack's own ratios
    rho_p: float | None = None
    rho_n: float | None = None
    dense: bool = False
    fallback_cosine: float | None = None
    record: Path | None = None
    record_fps: int = 10
    learn: bool = False
    learn_min_episodes: int = 2
    learn_batch: int = 4
    learn_preset: str = "default"
    seed: int = 0
    dtype: str = "auto"  # runtime.precision: auto | float32 | bfloat16
    calibrate: str = "auto"  # runtime.deploy.DeployConfig.calibrate: auto | on | off
    verify: str = "sample"  # runtime.deploy.DeployConfig.verify: sample | full | none
    camera_map: dict[str, str] = field(default_factory=dict)  # robot camera → checkpoint camera
    lerobot_version: str | None = None  # --lerobot-version, for a checkpoint whose files cannot tell
    skip_steps: int = 0  # runtime.deploy.DeployConfig.skip_steps

    def model_args(self) -> list[str]:
        """The model options again, for the learner's child processes."""
        args = ["--model", str(self.model)]
        if self.config:
            args += ["--config", self.config]
        if self.tokenizer:
            args += ["--tokenizer", str(self.tokenizer)]
        if self.lerobot_version:
            args += ["--lerobot-version", self.lerobot_version]
        return args + ["--dtype", self.dtype]


@dataclass
class Serving:
    server: object  # runtime.server.PolicyServer
    bundle: object
    recorder: object | None
    learner: object | None
    refused: dict = field(default_factory=dict)  # --pack-dir packs that could not be opened: {name: why}
    set_aside: list = field(default_factory=list)  # (pack given, the pack that serves its task instead)

    def close(self) -> None:
        if self.recorder is not None:
            self.recorder.close()  # writes what is buffered; the learner may still be offered episodes
        if self.learner is not None:
            self.learner.close()


def packs_model(packs, opts: ServeOptions) -> tuple:
    """The model the packs were built with (their `model_source` and its load options) → (model, config, tokenizer,
    lerobot_version); `embedded` without packs. Packs of different models are refused: pass --model."""
    from builders.preflight import pack_model
    from runtime.sources import EMBEDDED

    chosen: dict[str, tuple] = {}
    for p in packs:
        c = pack_model(None, opts.config, opts.tokenizer, p.attrs, p.url, opts.lerobot_version)
        chosen.setdefault(c.model, (p.url, c))
    if len(chosen) > 1:
        built = "; ".join(f"{url}: {m}" for m, (url, _) in chosen.items())
        raise BadInputError(f"the packs were built by different models ({built}); pass --model to serve one of them "
                            "and rebuild the others with it")
    if not chosen:
        return EMBEDDED, opts.config, opts.tokenizer, opts.lerobot_version
    c = next(iter(chosen.values()))[1]
    return c.model, c.config, c.tokenizer, c.lerobot_version


def assemble(opts: ServeOptions, server_config, storage_options=None, on_call=None, on_learn=None) -> Serving:
    from runtime.deploy import DeployConfig, PackRegistry
    from runtime.pack import open_pack
    from runtime.policy import load_bundle
    from runtime.ratios import PRESETS, Ratios
    from runtime.recorder import Recorder
    from runtime.server import build_server

    if opts.learn and opts.pack_dir is None:
        raise BadInputError("--learn writes new pack versions into a --pack-dir; give one")
    if not (opts.packs or opts.pack_dir or opts.dense):
        raise BadInputError("give at least one --pack, a --pack-dir, or --dense for the baseline")
    if opts.learn and opts.dense:
        raise BadInputError("--learn builds packs to serve; drop --dense")
    packs = [open_pack(p, storage_options(p) if storage_options else None) for p in opts.packs]  # before the model
    refused: dict[str, str] = {}
    if opts.pack_dir is not None:
        from builders.learn import pack_dir_packs

        found, refused = pack_dir_packs(opts.pack_dir)
        packs += found
    if opts.model is None:
        opts.model, opts.config, opts.tokenizer, opts.lerobot_version = packs_model(packs, opts)
    bundle = load_bundle(opts.model, config=opts.config, tokenizer=opts.tokenizer, dtype=opts.dtype,
                         lerobot_version=opts.lerobot_version)
    if opts.camera_map:
        try:
            bundle.spec = bundle.spec.with_camera_map(opts.camera_map)
        except ValueError as exc:
            raise BadInputError(str(exc)) from None
    base = PRESETS[opts.preset] if opts.preset else None
    source = f"preset {opts.preset}" if opts.preset else "pack"
    if opts.rho_p is not None or opts.rho_n is not None:
        source = "explicit" + (f" over preset {opts.preset}" if opts.preset else "")

    def served(p) -> Ratios:
        own = base or Ratios(*p.ratios)
        return Ratios(opts.rho_p if opts.rho_p is not None else own.rho_p, opts.rho_n if opts.rho_n is not None else own.rho_n)

    # Packs a learner adds later are served at the preset when one was given, else at their own ratios.
    deploy = DeployConfig(fallback_cosine=opts.fallback_cosine, dense=opts.dense, ratios=base,
                          pack_ratios={p.url: served(p) for p in packs}, ratios_source=source, calibrate=opts.calibrate,
                          verify=opts.verify, skip_steps=opts.skip_steps)
    registry = PackRegistry(packs)
    recorder = learner = None
    if opts.learn and opts.record is None:
        opts.record = opts.pack_dir / "recordings"
    if opts.record is not None:
        recorder = Recorder(opts.record, bundle.spec, bundle.action_dim, bundle.cfg.chunk_size,
                            {"model": bundle.source, "model_fingerprint": bundle.fingerprint(),
                             "model_config": bundle.cfg.name, **bundle.meta.get("load_options", {})},
                            fps=opts.record_fps)
    if opts.learn:
        from builders.learn import Learner

        learner = Learner(opts.pack_dir, opts.record, registry, opts.model_args(), opts.learn_min_episodes,
                          opts.learn_batch, opts.preset or opts.learn_preset, on_event=on_learn)
        recorder.on_episode = learner.offer
    try:
        def extra() -> dict:
            return {**({"learn": learner.status()} if learner is not None else {}),
                    **({"packs_refused": refused} if refused else {})}

        server = build_server(bundle, registry, deploy, server_config, seed=opts.seed, on_call=on_call, recorder=recorder,
                              health_extra=extra)
    except BaseException:
        Serving(None, bundle, recorder, learner).close()
        raise
    return Serving(server, bundle, recorder, learner, refused, registry.set_aside)
