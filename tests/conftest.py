import torch

torch.set_num_threads(min(2, torch.get_num_threads()))

# Group orders every equivariance property is tested over (odd and even, the paper's 4/8/16).
ORDERS = [1, 2, 3, 4, 5, 6, 8, 16]
