"""Independent references and measurement helpers, shared by tests/, benchmarks/ and convert's --verify.

- torch_models.py, torch_recipe.py, torch_moco.py: PyTorch versions of the ResNet and PoseContrast head, of the
  paper's training step and of the official MoCo v2 step, written independently of pcjax: the other side of every
  torch comparison;
- torch_functional.py: a functional torch forward of a ResNet and the head straight from state_dicts, what
  convert's --verify compares converted weights with;
- timing.py: the one timer of the benchmarks (wall, process-CPU and thread-CPU seconds); memory.py: the one
  resident-memory reader.

Importing this package imports nothing else: torch is imported only by the torch_* modules.
"""
