# Raw scan -> clean mesh -> dense map to a template.
# Run:  scanmatch run scan_to_template \
#           --set inputs.scan=SCAN.ply --set inputs.template=TEMPLATE.ply --out DIR
# Any key can be set here or with --set section.key=value. Every key and its
# default is defined once, in scanmatch/options.py; to see them all with the
# values this file gives, run:  scanmatch run scan_to_template --print-config
name: scan_to_template

inputs:
  scan: null              # file, glob ("scans/*.ply"), list, or @list.txt (one path per line)
  template: null          # the full template mesh (same units as the scan)
  template_symmetry: null # optional left/right self-map of the template (one index per line): fixes mirror flips
  scan_ground_truth: null # optional per-point ground truth (.gt.txt) to score the result

clean:                    # lengths are in multiples of the scan's point spacing (unit-free)
  voxel_factor: 0.0       # 0 = keep every point; 2-4 thins dense scans
  keep_largest: true      # drop floating clusters

reconstruct:
  method: poisson         # or ball_pivoting

remesh:
  target_vertices: 8000

match:                    # the pipeline's matcher defaults: scanmatch/options.py, PIPELINE_MATCH_DEFAULTS
  k: 50
  orientation: auto       # mirror test and limb-swap repair against inputs.template_symmetry when given

export:
  colored_ply: true       # mesh_colored.ply + template_colored.ply: same colour = same point
  corr: false
  textured: true          # mesh_textured.obj + .mtl + .png (opens textured in MeshLab and Blender)
  scan_colors: true       # a scan with RGB: its colours in the template's texture (template_scan_colors.png)
  contact_sheet: true     # contact_sheet.png: scan and template, front and back, same colours

run:
  jobs: 0                 # batch workers (0 = one per core)
