"""Test-session settings.

The tests evaluate many small tensors; with several OpenMP threads each tiny op pays for
waking the thread pool (milliseconds on a loaded 2-core machine), so the suite runs on one.
Their tolerances also hold with more threads (batched and single-state factorisations then
round differently; the comparisons allow for it).
"""

import torch

torch.set_num_threads(1)
