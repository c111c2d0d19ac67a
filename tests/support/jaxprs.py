"""Walking a jaxpr, for the tests that check which operations a traced function runs and in which dtype
(tests/test_train_step.py, tests/test_evaluate.py)."""

import jax.extend.core

# the operations that multiply-accumulate: XLA's convolution and matrix product, and pcjax.onednn's FFI calls
PRODUCTS = ("conv_general_dilated", "dot_general", "ffi_call")


def all_eqns(jaxpr):
    """The equations of a jaxpr and of every jaxpr nested in it (jit-wrapped jnp functions, custom_jvp/vjp, ...)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for param in eqn.params.values():
            for sub in param if isinstance(param, (list, tuple)) else (param,):
                inner = getattr(sub, "jaxpr", sub)
                if isinstance(inner, jax.extend.core.Jaxpr):
                    yield from all_eqns(inner)
