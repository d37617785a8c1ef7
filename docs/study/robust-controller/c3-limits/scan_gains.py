import sys
sys.path.insert(0, "docs/study/robust-controller/c3-limits")
from scan import grid, summary
for spec in sys.argv[1:]:
    rb = dict((k, float(v)) for k, v in (kv.split("=") for kv in spec.split(",")))
    res = grid(rb, "Rm"); lost, above, wr = summary(res)
    print(f"{spec}: R exact {' '.join(f'{x:.2f}' for x in res['R (exact mode 1)'])} | worst mm/row {' '.join(f'{x:.2f}' for x in wr)} | lost {lost} above {above}", flush=True)
