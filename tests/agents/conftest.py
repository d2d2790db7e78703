"""One torch thread for the agent tests: on a shared 2-core machine two threads contend."""

import torch

torch.set_num_threads(1)
