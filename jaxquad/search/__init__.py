"""Searches through the closed loop by its gradients: gain tuning and the worst-case plant.

Both differentiate the vmapped closed loop (``jax.grad`` through :func:`jaxquad.simulate.simulate`,
the QP by implicit differentiation), both score a sample by the cost of :mod:`jaxquad.objective`,
and both put parameter values onto the loop through the study's parameter registry.
"""
