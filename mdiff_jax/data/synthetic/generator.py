"""Generating synthetic scenes: seeding, batched simulation, acceptance checks and writing datasets."""

from __future__ import annotations

import collections
import dataclasses
import json
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from mdiff_jax.data import io
from mdiff_jax.data.synthetic import assembly, clock, drivers, roads, traffic

MAX_ATTEMPTS = 25  # a scene whose expert collides or runs out of road is redrawn with the next attempt number
BATCH_SIZE = 128  # scenes simulated together by default: the fastest per scene on a 2-core CPU (64 and 256 slower)


@dataclasses.dataclass
class SimulatedWorld:
    """One simulated attempt at a scene, with everything the assembly and the tests need."""

    seed: int
    index: int
    attempt: int
    network: roads.RoadNetwork
    geometry: traffic.SceneGeometry
    population: traffic.Population
    packed: dict  # this scene's slice of the packed batch (arrays without the batch axis)
    records: dict  # this scene's simulation records [steps, ...] over the whole simulation
    tracks: assembly.Tracks  # world tracks over the log window
    lights: np.ndarray  # [arms, log steps] light states over the log window
    rejection: str  # "" if accepted, else why the attempt was rejected


def scene_rng(seed: int, index: int, attempt: int) -> np.random.Generator:
    """The generator of one attempt at scene ``index``: independent of how many scenes are made, or in what order."""
    return np.random.default_rng(np.random.SeedSequence([seed, index, attempt]))


def log_steps(data_config) -> tuple[int, int]:
    """(past steps incl. the current one, total log steps) of the sim_ log for a data config."""
    if data_config.time_len > clock.LOG_PAST_STEPS:
        raise ValueError(f"time_len {data_config.time_len} exceeds the simulated past ({clock.LOG_PAST_STEPS} steps)")
    if data_config.future_len > clock.LOG_FUTURE_STEPS:
        raise ValueError(f"future_len {data_config.future_len} exceeds the simulated future ({clock.LOG_FUTURE_STEPS})")
    return data_config.time_len, data_config.time_len + clock.LOG_FUTURE_STEPS


def simulate_worlds(
    seed: int,
    keys: Sequence[tuple[int, int]],
    data_config,
    road_type: int | None = None,
    style: int | None = None,
) -> list[SimulatedWorld]:
    """Builds and simulates one attempt per (index, attempt) key, batched over the keys."""
    if not 0 <= seed < 2**31:
        raise ValueError(f"seed {seed} must be in [0, 2**31) (it is stored as meta_seed, int32)")
    past, steps = log_steps(data_config)
    start = clock.WARMUP_STEPS + clock.LOG_PAST_STEPS - past  # the log ends at the simulation's end
    built = []
    for index, attempt in keys:
        rng = scene_rng(seed, index, attempt)
        network = roads.build_network(rng, road_type)
        geom = traffic.SceneGeometry(network)
        built.append((network, geom, traffic.populate(rng, network, geom, style)))
    packed = traffic.pack([pop for _, _, pop in built], [geom for _, geom, _ in built])
    records = traffic.simulate(packed, start + steps)
    worlds = []
    for b, ((index, attempt), (network, geom, pop)) in enumerate(zip(keys, built)):
        tracks = assembly.build_tracks(geom, packed, b, records, pop, start, steps)
        lights = packed["lights"][b, :, start : start + steps]
        worlds.append(
            SimulatedWorld(
                seed=seed,
                index=index,
                attempt=attempt,
                network=network,
                geometry=geom,
                population=pop,
                packed={name: value[b] for name, value in packed.items()},
                records={name: value[:, b] for name, value in records.items()},
                tracks=tracks,
                lights=lights,
                rejection=_rejection(records, b, tracks, start, steps),
            )
        )
    return worlds


def _rejection(records: dict, b: int, tracks: assembly.Tracks, start: int, steps: int) -> str:
    """Why an attempt cannot be used as expert data ("" if it can)."""
    if not records["active"][start : start + steps, b, 0].all():
        return "ego route too short"
    if assembly.ego_collisions(tracks).any():
        return "ego collision"
    return ""


def scene_meta(world: SimulatedWorld) -> dict:
    """The ``meta_*`` keys and the scenario id strings of an accepted world."""
    pop = world.population
    road_type = roads.RoadType(world.network.road_type)
    meta = {
        "map_name": np.array(f"synthetic_{road_type.name.lower()}"),
        "token": np.array(f"{world.seed}_{world.index:06d}"),
        "meta_style": np.int32(pop.styles[0]),
        "meta_road_type": np.int32(road_type),
        "meta_ego_maneuver": np.int32(world.network.ego.maneuver),
        "meta_traffic_density": np.int32(pop.density),
        "meta_seed": np.int32(world.seed),
        "meta_index": np.int32(world.index),
        "meta_attempt": np.int32(world.attempt),
    }
    for name in drivers.PARAMETER_NAMES:
        meta[f"meta_{name}"] = np.float32(pop.params[name][0])
    return meta


def window_steps(data_config, windows: int) -> list[int]:
    """The current steps of a world's ``windows`` scenes, spread evenly from the log's own (``time_len - 1``) to the
    last that still has ``future_len`` steps after it."""
    first, steps = data_config.time_len - 1, log_steps(data_config)[1]
    last = steps - 1 - data_config.future_len
    return sorted({int(round(x)) for x in np.linspace(first, last, windows)}) if windows > 1 else [first]


def to_scenes(world: SimulatedWorld, data_config, windows: int = 1) -> list[dict]:
    """The scene arrays of an accepted world: its own (with the ``sim_*`` records of a closed loop), then
    ``windows - 1`` training windows further into the same drive (the Diffusion Planner keys and ``meta_*``)."""
    lanes = assembly.lane_table(world.geometry)
    blocks = assembly.route_roadblocks(lanes, world.network.ego.route)
    meta = scene_meta(world)
    return [assembly.assemble(data_config, world.tracks, lanes, blocks, world.network, world.lights,
                              dict(meta, meta_window=np.int32(k)), now=now)
            for k, now in enumerate(window_steps(data_config, windows))]


def to_scene(world: SimulatedWorld, data_config) -> dict:
    """The scene arrays of an accepted world."""
    return to_scenes(world, data_config)[0]


def accepted_worlds(
    seed: int,
    indices: Sequence[int],
    data_config,
    batch_size: int = BATCH_SIZE,
    road_type: int | None = None,
    style: int | None = None,
) -> list[SimulatedWorld]:
    """The first accepted attempt of every scene index (attempts 0, 1, ... until one passes the checks).

    Raises:
      RuntimeError: a scene found no acceptable attempt in MAX_ATTEMPTS.
    """
    attempt = {index: 0 for index in indices}
    accepted = {}
    pending = list(indices)
    while pending:
        batch, pending = pending[:batch_size], pending[batch_size:]
        for world in simulate_worlds(seed, [(i, attempt[i]) for i in batch], data_config, road_type, style):
            if not world.rejection:
                accepted[world.index] = world
                continue
            attempt[world.index] += 1
            if attempt[world.index] >= MAX_ATTEMPTS:
                raise RuntimeError(f"scene {world.index} (seed {seed}): no acceptable attempt ({world.rejection})")
            pending.append(world.index)
    return [accepted[i] for i in indices]


def generate_scenes(
    seed: int,
    indices: Sequence[int],
    data_config,
    batch_size: int = BATCH_SIZE,
    road_type: int | None = None,
    style: int | None = None,
) -> list[dict]:
    """Scene dicts (Diffusion Planner keys + ``sim_*`` + ``meta_*``) for the given indices of dataset ``seed``.

    Scene ``i`` depends only on (seed, i) (and on ``road_type`` / ``style`` if forced), never on the other indices.
    """
    return [to_scene(w, data_config) for w in accepted_worlds(seed, indices, data_config, batch_size, road_type, style)]


def scene_path(out_dir, index: int, window: int = 0) -> Path:
    return Path(out_dir) / (f"scene_{index:06d}.npz" if window == 0 else f"scene_{index:06d}_w{window}.npz")


def _write_chunk(args) -> dict:
    """Worker: generate and write one chunk of scenes; returns its counts."""
    out_dir, seed, indices, data_config, compress, batch_size, road_type, style, windows = args
    counts = collections.Counter()
    for world in accepted_worlds(seed, indices, data_config, batch_size, road_type, style):
        for window, scene in enumerate(to_scenes(world, data_config, windows)):
            io.save_scene(scene_path(out_dir, world.index, window), scene, data_config, compress=compress)
        counts[("style", drivers.STYLE_NAMES[world.population.styles[0]])] += 1
        counts[("road_type", roads.RoadType(world.network.road_type).name.lower())] += 1
        counts[("maneuver", roads.Maneuver(world.network.ego.maneuver).name.lower())] += 1
        counts[("density", traffic.Density(world.population.density).name.lower())] += 1
        counts[("retries", "total")] += world.attempt
    return {"count": len(indices), "counts": counts}


def write_dataset(
    out_dir,
    num_scenes: int,
    seed: int,
    data_config,
    num_workers: int = 2,
    compress: bool = True,
    batch_size: int = BATCH_SIZE,
    road_type: int | None = None,
    style: int | None = None,
    progress: Callable[[int, int, float], None] | None = None,
    windows: int = 1,
) -> dict:
    """Writes ``num_scenes`` scene files and ``summary.json`` to ``out_dir``; returns the summary.

    Args:
      out_dir: destination folder (created).
      num_scenes: scenes 0 .. num_scenes - 1 of dataset ``seed``.
      seed: dataset seed.
      data_config: ``config.data``.
      num_workers: processes (1: in this process).
      compress: zlib-compressed npz members (smaller files, slower writing).
      batch_size: scenes simulated together.
      road_type: force one :class:`roads.RoadType` (None: the mixture).
      style: force one :class:`drivers.Style` for the ego (None: the mixture).
      progress: called as progress(done, total, elapsed seconds) after every chunk.
      windows: scenes per simulated world (:func:`to_scenes`): 1 writes ``scene_<index>.npz``; more add training
        windows ``scene_<index>_w<k>.npz`` further into the same drives.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    chunks = [list(range(s, min(s + batch_size, num_scenes))) for s in range(0, num_scenes, batch_size)]
    jobs = [(str(out_dir), seed, chunk, data_config, compress, batch_size, road_type, style, windows)
            for chunk in chunks]
    counts = collections.Counter()
    done = 0
    begin = time.perf_counter()
    if num_workers > 1 and len(jobs) > 1:
        context = multiprocessing.get_context("spawn")  # no inherited state (e.g. an initialised JAX) in workers
        with context.Pool(num_workers) as pool:
            results = pool.imap_unordered(_write_chunk, jobs)
            for result in results:
                done += result["count"]
                counts.update(result["counts"])
                if progress:
                    progress(done, num_scenes, time.perf_counter() - begin)
    else:
        for job in jobs:
            result = _write_chunk(job)
            done += result["count"]
            counts.update(result["counts"])
            if progress:
                progress(done, num_scenes, time.perf_counter() - begin)
    elapsed = time.perf_counter() - begin

    def group(name):
        return dict(sorted((key, n) for (kind, key), n in counts.items() if kind == name))

    summary = {
        "num_scenes": num_scenes,
        "windows": windows,
        "seed": seed,
        "compress": compress,
        "num_workers": num_workers,
        "elapsed_s": round(elapsed, 2),
        "scenes_per_s": round(num_scenes / max(elapsed, 1e-9), 2),
        "style_counts": {name: group("style").get(name, 0) for name in drivers.STYLE_NAMES},
        "style_probabilities": dict(zip(drivers.STYLE_NAMES, drivers.STYLE_PROBABILITIES.tolist())),
        "road_type_counts": group("road_type"),
        "maneuver_counts": group("maneuver"),
        "density_counts": group("density"),
        "redrawn_attempts": counts[("retries", "total")],
        "sim_num_steps": log_steps(data_config)[1],
        "data_config": data_config.to_dict() if hasattr(data_config, "to_dict") else dict(data_config),
    }
    tmp = out_dir / f".summary.{os.getpid()}.json"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    os.replace(tmp, out_dir / "summary.json")
    return summary
