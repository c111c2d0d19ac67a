"""Independent references shared by tests/ and benchmarks/: PyTorch versions of the ResNet and PoseContrast head
(torch_models.py), of the paper's training step (torch_recipe.py) and of the official MoCo v2 step (torch_moco.py),
written independently of pcjax, the other side of every torch comparison.

Importing this package imports nothing else: torch is imported only by the torch_* modules.
"""
