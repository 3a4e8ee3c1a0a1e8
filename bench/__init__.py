"""`make bench` (bench/__main__.py): every area's figures, measured side by side in one run."""
import os

# Single-threaded figures, like with like (each module also runs OpenCV on one thread): numpy's
# OpenBLAS would run the paper pipeline's frame-sized product on two threads, whose spinning
# workers make it 4× slower when the other core is busy (8.0 ms against 1.9 ms per frame measured).
# Set before numpy loads (`python -m bench` imports this package first); subprocesses inherit it.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
