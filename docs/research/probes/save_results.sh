#!/bin/bash
# usage: savres.sh RUN  (from /work/wt17)
set -e
r=$1; mkdir -p results/probes17/$r
cp runs/$r/diag.csv results/probes17/$r/
PYTHONPATH=/work/wt17 /work/main/.venv/bin/python -m benchmarks.probes.summarize runs/$r > results/probes17/$r/summary.md
/work/main/.venv/bin/python -c "
import numpy as np,glob,csv;d=np.load(sorted(glob.glob('runs/$r/logs/anq/*/evaluations.npz'))[-1])
w=csv.writer(open('results/probes17/$r/evaluations.csv','w'));w.writerow(['timestep','mean','std','ep_len'])
[w.writerow([t,round(r.mean(),1),round(r.std(),1),round(l.mean(),1)]) for t,r,l in zip(d['timesteps'],d['results'],d['ep_lengths'])]"
