"""One torch thread per test process: the tests use small tensors, where more threads only
add overhead, and `make test` runs two pytest workers on a 2-core machine."""

import torch

torch.set_num_threads(1)
