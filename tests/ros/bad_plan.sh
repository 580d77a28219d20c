source "$(dirname "$0")/lib.sh"
node n -p plan.segmentation:=/nonexistent/kidney.seg.nrrd -p plan.initial_guess:=/nonexistent/guess.json >/dev/null
result start "$("$bin/safemargin_node" call start_swab --timeout 60)"
result compute "$("$bin/safemargin_node" call compute_margin --timeout 60)"
result status "$("$bin/safemargin_node" status --timeout 10)"
