import os

# Two cores on the CI machine: keep torch and FAISS from oversubscribing them.
os.environ.setdefault("OMP_NUM_THREADS", "2")
