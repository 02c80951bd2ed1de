import torch

# The trainer tests use tiny networks; one thread avoids oversubscribing the shared 2-core machine.
torch.set_num_threads(1)
