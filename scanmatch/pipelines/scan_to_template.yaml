# Raw scan -> clean mesh -> dense map to a template.
# Run:  scanmatch run pipelines/scan_to_template.yaml \
#           --set inputs.scan=SCAN.ply --set inputs.template=TEMPLATE.ply --out DIR
# Any key below can be overridden with --set section.key=value.
name: scan_to_template

inputs:
  scan: null              # file, glob ("scans/*.ply"), list, or @list.txt (one path per line)
  template: null          # the full template mesh (same units as the scan)
  template_symmetry: null # optional left/right self-map of the template (one index per line): fixes mirror flips
  scan_ground_truth: null # optional per-point ground truth (.gt.txt) to score the result

clean:                    # lengths are in multiples of the scan's point spacing (unit-free)
  nb_neighbors: 20        # statistical outlier removal
  std_ratio: 2.0
  radius_factor: 4.0      # radius outlier removal
  voxel_factor: 0.0       # 0 = keep every point
  keep_largest: true      # drop floating clusters

normals:
  k: 30
  orient: outward

reconstruct:
  method: poisson         # or ball_pivoting
  depth: 8
  density_quantile: 0.02  # trim the least supported Poisson vertices

remesh:
  target_vertices: 8000
  method: isotropic       # or decimate

match:
  k: 50
  refine_rounds: 5
  max_iter: 300           # descriptor solves: reconstructed scans need longer ones than SHREC'16 (150)
  refine_iter: 60         # per refinement round (SHREC'16: 15); 150 / 40 here measured 10.2 against 6.2 on FAUST
  starts: 3               # solver seeds, one candidate each (winner: see pick)
  coarse_ks: [30]         # each seed also from a 30-function basis: 6 candidates (matcher default: none)
  pick: consensus         # the candidate the others agree with (matcher default: lowest objective)
  orientation_weight: 2.0 # orientation-preserving solver term: keeps left and right apart (0 = off)
  refine_orientation: true  # keep that term in the refinement rounds too (FAUST default pairs 5.41 against 5.74 without)
  orientation: auto       # then a mirror test and limb-swap repair against inputs.template_symmetry when given

export:
  colored_ply: true       # mesh_colored.ply + template_colored.ply: same colour = same point
  corr: false

run:
  jobs: 0                 # batch workers (0 = one per core)
