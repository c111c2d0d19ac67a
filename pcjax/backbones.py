"""What an encoder family gives the rest of pcjax: one record per family, registered in `pcjax.model.BACKBONES`.

Every consumer goes through the record, never through the family's module: the model (init, forward, the
architecture a tree holds), batch-norm folding (`pcjax.fold`: which BatchNorm follows which conv) and the torch
converter (`pcjax.convert.layout`: the torch names of the family's tensors). A new backbone is a module with these
functions, one `Backbone` and its entries in `pcjax.model.BACKBONES`.
"""

from collections.abc import Callable, Mapping
from dataclasses import dataclass


@dataclass(frozen=True, eq=False)
class Backbone:
    """One encoder family (e.g. ResNet-18/34/50/101), named by the architectures registered for it.

    init(key, arch) -> (params, state), nested dicts; apply(params, state, x (N, H, W, 3), *, train, axis_name)
    -> (features (N, feature_dim(arch)), new_state), also on the trees `pcjax.fold` folded (a conv with a bias and
    no BatchNorm after it). arch_of(params) -> the architecture a params tree of this family holds (also folded
    or lacking its state); ValueError saying what it holds for a variant of the family that has no name;
    KeyError, TypeError, IndexError or AttributeError for a tree of another family.
    bn_after: {conv name: the BatchNorm after it}, siblings in one dict at any depth of the tree (pcjax.fold).
    torch_prefixes: ((pcjax dotted prefix, torch state_dict prefix), …) where the torch module names differ from
    pcjax's (e.g. ("stem.conv", "features.0")); () when the pcjax tree is keyed like the torch state_dict.
    """

    init: Callable
    apply: Callable
    feature_dim: Callable[[str], int]
    arch_of: Callable[[dict], str]
    bn_after: Mapping[str, str]
    torch_prefixes: tuple[tuple[str, str], ...] = ()

    def torch_name(self, key: str) -> str:
        """pcjax dotted key of an encoder tensor (`stem.conv.weight`) -> its torch state_dict name."""
        return _renamed(key, self.torch_prefixes)

    def pcjax_name(self, name: str) -> str:
        """torch state_dict name of an encoder tensor -> its pcjax dotted key; inverse of torch_name."""
        return _renamed(name, tuple((torch, pcjax) for pcjax, torch in self.torch_prefixes))


def _renamed(name: str, prefixes: tuple) -> str:
    """name with the first matching (old, new) prefix replaced, whole dotted parts only; unchanged if none match."""
    for old, new in prefixes:
        if name == old or name.startswith(old + "."):
            return new + name[len(old) :]
    return name
