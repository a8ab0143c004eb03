"""The paper's mathematics: numpy and scipy only, arrays in, arrays out.

Modules follow the paper: ``graph`` (L_F), ``design`` (Algorithm 1), ``formation``
(h_i, h_i'), ``potential`` (Eqs. 17-20), ``observers``, ``law`` (Eqs. 5 and 21),
``dynamics`` (linear models and zero-order-hold stepping), ``stack`` (followers
stacked block-diagonally so that every function is evaluated across agents at once).
"""
