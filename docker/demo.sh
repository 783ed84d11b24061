#!/usr/bin/env bash
# Run the main demos in the image, as `make demo` does natively (degree 2, levels up to 5),
# on 2 ranks and without network, and copy their output (tables, pictures) to the host.
# Usage: docker/demo.sh [IMAGE] [OUT]     (default: dolfinx_st:latest, docker-out/demo)
set -euo pipefail

IMAGE="${1:-dolfinx_st:latest}"
OUT="${2:-docker-out/demo}"
DOCKER="${DOCKER:-docker}"
NAME="dolfinx_st-demo-$$"
trap '"$DOCKER" rm -f "$NAME" >/dev/null 2>&1 || true' EXIT

"$DOCKER" run --name "$NAME" --network none -w /tmp/demo \
    -e DOLFINX_ST_DEMO_ORDERS=2 -e DOLFINX_ST_DEMO_LEVELS=5 \
    -e DOLFINX_ST_PAPER_RESULTS=/src/tests/data/paper_results.json \
    "$IMAGE" bash -c 'set -e; for d in demo_geometry_convergence demo_l2_projection; do
        mpiexec -n 2 python /src/demos/$d.py 2>&1 | tee $d.log; done'
rm -rf "$OUT"
mkdir -p "$(dirname "$OUT")"
"$DOCKER" cp "$NAME:/tmp/demo" "$OUT"
echo "[docker-demo] output in $OUT: $(find "$OUT" -type f | wc -l) files, $(find "$OUT" -name '*.png' | wc -l) pictures"
