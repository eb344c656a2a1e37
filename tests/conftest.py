import os

# Two cores on the CI machine: one thread each for torch and FAISS keeps them from oversubscribing
# the cores (OpenMP threads spinning against each other made tests several times slower).
os.environ.setdefault("OMP_NUM_THREADS", "1")

import faiss  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
faiss.omp_set_num_threads(1)
