"""Synthetic driving scenes in the Diffusion Planner npz format, with closed-loop replay records.

Each scene is a small simulated world: a road network (:mod:`.roads`: straight multi-lane roads with lane drops and
work zones, smooth curves, signalised four-way intersections with left / straight / right connectors, on-ramp
merges; varying and sometimes unpublished speed limits; crosswalks), traffic (:mod:`.traffic`: IDM vehicles with lane
changes, cyclists, pedestrians who cross at crosswalks, parked vehicles, static objects) and an expert ego driven by
an IDM driver whose style is drawn from a mixture (:mod:`.drivers`: 70 % ordinary, 10 % each hurried, cautious,
smooth). 4 s of warm-up are simulated, then a log of ``time_len`` (21) past steps including the current one and 150
future steps at 0.1 s; :mod:`.assembly` turns it into the arrays below. Attempts whose expert collides (oriented
boxes, any agent, any logged step) or runs out of road are redrawn (``meta_attempt``). Scene ``i`` of dataset
``seed`` depends only on (seed, i), never on how many scenes are made or how they are batched.

Entry points: :func:`generate_scenes` (scene dicts), :func:`write_dataset` (files + ``summary.json``; the program is
``experiments/make_synthetic.py``), :func:`simulate_worlds` / :func:`accepted_worlds` (the simulated worlds, for
tests and analysis).

**Diffusion Planner keys** (``mdiff_jax.data.scene``; sizes from ``config.data``) follow
``shared/design/reference_architecture.md`` §8 exactly: ego frame at the current rear-axle pose; neighbours are the
agents present now (vehicles, parked vehicles, pedestrians, bicycles), nearest first, at most 10 pedestrians +
bicycles unless slots would stay empty, frames before an agent appeared copy its nearest frame, empty slots zero;
``static_objects`` the 5 nearest cones / barriers / signs / generic objects; lanes and connectors within 100 m,
nearest first (minimum point distance), 20 points by arc length, (dx, dy) = next - current (0 at the last point),
boundaries as left - centre / right - centre, traffic-light one-hot (unknown for lanes without a light); route lanes
are the lanes of the ego route's roadblocks (including its first 100 m behind the start) within 100 m.

**sim_ keys** (everything in the same ego frame, metres, radians, m/s; T = ``sim_num_steps`` = time_len + 150 =
171; rows padded with zeros / False / -1 to fixed sizes so scenes batch):

=============================  ===============  ==========================================================================
key                            shape, dtype     meaning
=============================  ===============  ==========================================================================
sim_num_steps                  () int32         T
sim_current_index              () int32         log index of the current step (time_len - 1 = 20); the npz futures are
                                                steps current+1 .. current+80
sim_dt                         () float32       0.1 s
sim_ego_state                  (T, 7) float32   rear axle x, y, heading, vx, vy, ax, ay; velocity and acceleration are
                                                vectors in this (fixed) frame, not body-frame components
sim_ego_lane                   (T,) int32       sim lane row holding the ego's rear axle (-1: none, e.g. mid-turn in a
                                                lane not kept)
sim_ego_size                   (2,) float32     width, length (nuPlan Pacifica: 2.297, 5.176)
sim_ego_rear_axle_to_center    () float32       1.461: box centre = rear axle + 1.461 (cos h, sin h)
sim_ego_wheelbase              () float32       3.089
sim_agent_state                (64, T, 5) f32   box centre x, y, heading, vx, vy; zero where invalid
sim_agent_valid                (64, T) bool     agent exists at the step (vehicles enter / leave at the world's edges)
sim_agent_size                 (64, 2) float32  width, length
sim_agent_type                 (64,) int32      0 vehicle (parked ones too), 1 pedestrian, 2 bicycle, 3 static object;
                                                -1 padding
sim_agent_static_type          (64,) int32      type 3 only: 0 czone sign, 1 barrier, 2 traffic cone, 3 generic object
                                                (the static_objects one-hot order); else -1
sim_agent_slot                 (64,) int32      the agent's row in neighbor_agents_past / _future, else -1. Rows
                                                0 .. n-1 ARE slots 0 .. n-1; further rows (nearest the ego's logged path
                                                first) are agents outside the npz
sim_agent_static_slot          (64,) int32      the agent's row in static_objects, else -1
sim_agent_lane                 (64, T) int32    sim lane row under a vehicle / bicycle (during a lane change: the lane it
                                                is leaving), -1 otherwise
sim_lane_centerline            (160, 21, 2)     lane / connector centre line in driving direction, 21 points equally
                                                spaced by arc length; f32
sim_lane_left, sim_lane_right  (160, 21, 2)     left / right boundary points (absolute positions, not offsets); f32
sim_lane_valid                 (160, 21) bool   real points (rows beyond the scene's lanes are padding)
sim_lane_speed_limit           (160,) float32   posted limit, 0 where unpublished
sim_lane_has_speed_limit       (160,) bool
sim_lane_successors            (160, 4) int32   successor lane rows (the next segment, or the connectors / lanes a lane
                                                leads to), -1 padded; a lane that ends (lane drop) has none
sim_lane_left_neighbor         (160,) int32     parallel same-direction lane to the left over the same stretch, -1
sim_lane_right_neighbor        (160,) int32     ... to the right
sim_lane_roadblock             (160,) int32     roadblock id: the parallel lanes of one road stretch share it, and so do
                                                the connectors between the same two intersection arms
sim_lane_is_connector          (160,) bool      intersection connector (turning path)
sim_traffic_light              (160, T) int8    0 green, 1 yellow, 2 red, 3 unknown (every lane without a light); a
                                                signalised connector's stop line is its first centre-line point
sim_route_lanes                (64,) int32      the ego route's lanes: every lane of each route roadblock, roadblocks in
                                                route order, lanes left to right; -1 padded
sim_crosswalk_polygon          (4, 4, 2) f32    crosswalk areas over the carriageway
sim_crosswalk_valid            (4,) bool
sim_intersection_polygon       (1, 8, 2) f32    junction area (between the stop lines)
sim_intersection_valid         (1, 8) bool      real vertices
=============================  ===============  ==========================================================================

The sim lanes are the (up to) 160 lane segments nearest the ego's logged path, i.e. the map crop a 15 s rollout
needs; the drivable area is the union of the lane polygons (left boundary, then the right one reversed) and the
intersection polygon. Lane segments are 25-45 m long, as in nuPlan maps.

**meta_ keys** (all 0-d) and scenario ids:

=============================  ========  =================================================================================
key                            dtype     meaning
=============================  ========  =================================================================================
meta_style                     int32     ego driving style: 0 ordinary, 1 hurried, 2 cautious, 3 smooth
                                         (the base / aggressive / conservative / comfortable strategies' tails)
meta_desired_speed_ratio       float32   desired speed / posted limit
meta_time_headway              float32   IDM time headway (s)
meta_min_gap                   float32   IDM standstill gap (m)
meta_max_accel                 float32   IDM maximum acceleration (m/s^2)
meta_comfortable_decel         float32   IDM comfortable deceleration (m/s^2)
meta_accel_time_constant       float32   first-order lag of the acceleration command (s): larger = smoother
meta_max_jerk                  float32   jerk limit outside emergencies (m/s^3): smaller = smoother
meta_lateral_accel             float32   comfortable lateral acceleration in curves (m/s^2)
meta_yellow_stop_decel         float32   deceleration the driver accepts to stop for a yellow light (m/s^2)
meta_lane_change_time          float32   lane-change duration (s)
meta_speed_wander              float32   relative amplitude of the slow desired-speed fluctuation
meta_overtake_speed_gain       float32   how much slower a leader must be (m/s) before the driver overtakes it
meta_road_type                 int32     0 straight, 1 curve, 2 intersection, 3 merge
meta_ego_maneuver              int32     0 keep lane, 1 lane change left, 2 right, 3 turn left, 4 straight through,
                                         5 turn right, 6 merge in from a ramp, 7 own lane ends (forced change)
meta_traffic_density           int32     0 light, 1 medium, 2 heavy
meta_seed, meta_index          int32     the dataset seed and scene index
meta_attempt                   int32     which redraw was accepted (0 almost always)
map_name, token                str (0-d) "synthetic_<road type>", "<seed>_<index:06d>" (the reference's scenario ids)
=============================  ========  =================================================================================
"""

from mdiff_jax.data.synthetic.assembly import meta_key_spec, sim_key_spec  # noqa: F401
from mdiff_jax.data.synthetic.generator import (  # noqa: F401
    accepted_worlds,
    generate_scenes,
    scene_path,
    simulate_worlds,
    write_dataset,
)
