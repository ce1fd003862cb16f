# A sequence of raw scans of one person -> every template vertex tracked through time.
# Run:  scanmatch run sequence_to_template \
#           --set inputs.frames='frames/*.ply' --set inputs.template=TEMPLATE.ply --out DIR
# Frames: a glob (natural order: frame2 before frame10), a list, or @list.txt (in its order).
# Each frame goes through the scan pipeline (the same sections as scan_to_template);
# frame t starts from frame t-1. Unlike single scans, dense frames are thinned before
# cleaning (clean.max_points 60000 unless set here: options.SEQUENCE_CLEAN_DEFAULTS), their
# maps get a shorter ZoomOut (match.zoom_k 100) and no contact sheet each (export.contact_sheet:
# the sequence draws its least sure frame), unless set here.
# Every key and its default is defined once, in scanmatch/options.py; to see them all:
#   scanmatch run sequence_to_template --print-config
name: sequence_to_template

inputs:
  frames: null            # the frames, in order
  template: null          # the full template mesh (same units as the scans)
  template_symmetry: null # optional left/right self-map of the template (one index per line)

remesh:
  target_vertices: 8000

match:
  k: 50
  orientation: auto

on_scan:                  # the template placed on each scan (template_on_scan.npz)
  coverage_radius: 3.0    # visible: inlier matches within this many scan edge lengths

sequence:
  start: warm             # warm: frame t starts from frame t-1's map; cold: every frame alone
  pc2: true               # tracks.pc2 + template_tracked.ply for Blender's Mesh Cache modifier

export:
  colored_ply: true
