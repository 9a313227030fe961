# Sublayer configuration: the one documented file.
# Every key is shown with its default and unit. Omit a key to keep its default.
# `sublayer process|serve|check|evaluate --config FILE` validates this file at start
# and names any unknown key or bad value. Command-line options override it.

nozzle:
  width: 0.8            # mm, inner nozzle diameter w (= path width d). Read from the G-code header when present.
  outer_diameter: 1.25  # mm, outer diameter tau of the nozzle tip (flat part)
  side_angle: 45        # degrees, inclination alpha of the nozzle's conical side

antialias:
  slicing_plane: 0.5    # fraction of h, position s of the slicing plane inside the layer (0.5 = mid-layer, every common slicer)
  min_thickness: 0.5    # fraction of h, local thickness kept >= this (paper: h/2)
  max_thickness: 1.5    # fraction of h, local thickness kept <= this (paper: 3h/2)
  min_thickness_w: 0.05 # fraction of w, physical lower bound on thickness
  max_thickness_w: 1.1  # fraction of w, physical upper bound on thickness
  resample: 1.0         # fraction of w, maximum segment length after resampling
  merge_tolerance: 0.005  # mm, resampled points collinear in 3D within this are merged back
  min_feedrate: 13      # mm/s, F_min where height changes fastest (paper: 13 mm/s)
  overlap_reduction: true # reduce flow where a raised path overlaps the layer above (paper 3.3), down to min_thickness_w
  hold_covered: true    # a top-surface path stays at the slab's top where the surface rises above the slab (under the next layer) instead of dropping back to the layer's Z as in the paper: no cut per top-skin line at the crest
  roles:                # extrusion roles that are anti-aliased, by the slicer's ;TYPE: label
    exclude: [skirt, brim, support, bridge, custom, wipe]  # roles left flat (substring of the label); a file without labels is anti-aliased everywhere but its first layer
  travel_clearance: 0.2 # mm, clearance above the highest raised bead when a travel is lifted

order:
  enabled: true         # split and reorder paths so the nozzle never ploughs an earlier, higher path
  time_budget: 100      # ms per layer for ordering; the seam-minimising search gets what splitting leaves (anytime: greedy at worst, best found is used)
  seam_distance: 4.0    # multiples of w: a next path starting this close to the last end is no seam
  reverse_perimeters: false # allow reversing perimeter direction (infill may always be reversed)
  plough_tolerance: 0.02 # mm, the checker counts a plough when the tip is this far below a printed bead; paths are split where either order would exceed it, ordered beyond half of it
  split_depth: 0.02     # mm, a path is split only where the wrong order would plough deeper than this (at least plough_tolerance); shallower ploughs are lifted
  max_expansions: 600   # count per layer, the seam search's budget (deterministic: the same input gives the same order offline and live); time_budget x 3 stays a safety net
  min_piece: 2.0        # multiples of w: no path is split into pieces shorter than this (a sliver costs a travel; what it would plough is lifted instead)

evaluate:
  samples: 20000        # count, points sampled on the mesh surface (area-uniform, seeded)
  seed: 1               # integer, sampling seed
  max_error: 0.3        # mm, top of the error maps' colour scale
  grid: 0.05            # mm, cell size of the printed-surface height field
  reach: 1.0            # mm, farthest distance searched along a sample's normal; further counts as this
  limits:               # printer limits for the print-time estimate; the file's own M201/M203/M204/M205 win
    feedrate_xy: 200    # mm/s, maximum X and Y feed rate (M203 X Y)
    feedrate_z: 12      # mm/s, maximum Z feed rate (M203 Z)
    feedrate_e: 60      # mm/s, maximum E feed rate (M203 E)
    accel_xy: 1000      # mm/s^2, maximum X and Y acceleration (M201 X Y)
    accel_z: 200        # mm/s^2, maximum Z acceleration (M201 Z)
    accel_e: 5000       # mm/s^2, maximum E acceleration (M201 E)
    accel_print: 1000   # mm/s^2, acceleration of extruding moves (M204 P)
    accel_travel: 1500  # mm/s^2, acceleration of travel moves (M204 T)
    accel_retract: 1500 # mm/s^2, acceleration of E-only moves (M204 R)
    jerk_xy: 8          # mm/s, X and Y jerk (M205 X Y)
    jerk_z: 0.4         # mm/s, Z jerk (M205 Z)
    jerk_e: 5           # mm/s, E jerk (M205 E)

printer:
  port: /dev/ttyACM0    # path of the printer's serial port, or "virtual" for the built-in simulated printer
  baudrate: 250000      # baud
  rx_buffer: 0          # bytes of the firmware's receive buffer for character counting; 0 = ping-pong (one line in flight)
  timeout: 30           # s without an answer before probing the printer with M105
  reconnect_interval: 2 # s between attempts to reopen a vanished port
  virtual_speedup: 20   # x, how much faster than real time the built-in virtual printer (port "virtual") runs moves and heats

host:
  link: /run/sublayer/printer   # path of the symlink to the pty that the print host opens as its printer
  group: dialout        # group owning the pty (mode 0660)

buffer:
  max_layers: 2         # layers buffered ahead of the printer before the host is held (no ok)
  max_lines: 20000      # lines buffered ahead of the printer before the host is held
  layer_deadline: 0.5   # fraction of the previous layer's estimated print time a layer may take to process; late layers pass through unmodified
  immediate: [M112, M108, M410, M105, M114, M115, M119, M27, M155, M31, M503, M524]  # commands that bypass the layer buffer
  cancel_markers: []    # host lines (exact text) that mean "job cancelled": drop what is buffered

api:
  bind: 127.0.0.1       # address the HTTP API and dashboard listen on
  port: 8765            # TCP port
  token: ""             # token for state-changing requests; empty = generated at first start, stored 0600 in the state dir
  public_reads: false   # true lets anyone who can reach the port read status (GET) without the token
  max_upload: 64        # MiB, largest mesh accepted by PUT /api/mesh
  state_dir: /var/lib/sublayer  # directory for the token and uploaded meshes; the API never touches files outside it
  max_share: 0.03       # fraction of the daemon's loop time that status/metrics/config/dashboard requests may take under load; beyond it they wait (the printer comes first)
