"""The library's defaults, in one place (Python API, CLI and demo all read them from here).

They are the paper's (Kwon & Park 2008, Sec. II-IV): four principal components per joint ("in the case
studies four components per joint explained at least 80 %"); more where the variance threshold asks for
more; a 5-state left-right HMM for hand raising and 7 states for the figure "3"; a weight box margin
delta = 0.3. Fewer components (e.g. the 1-2 that an 80 % threshold keeps on smooth data) give a weight
box that rarely reaches new boundary values.
"""
from __future__ import annotations

N_COMPONENTS = 4
"""Components per joint (at least; a joint whose variance threshold needs more keeps more):
``MovementPrimitive.learn`` without a component count keeps ``max(N_COMPONENTS, p_j(VARIANCE))`` for
joint j (capped by N - 1 demonstrations, M samples and the joint's rank). Four components and the
constant offset give each joint five weights, one more than the four boundary conditions of eq. (4),
so the weight box can meet new start/goal values with one degree of freedom left to optimise."""

VARIANCE = 0.8
"""PCA threshold of eq. (2): the smallest p whose eigenvalues explain this fraction."""

N_STATES = 5
"""HMM states when the movement does not name its own."""

N_STATES_BY_MOVEMENT = {"hand_raise": 5, "figure3": 7}
"""HMM states for the bundled synthetic movements (the paper's choices)."""

M = 100
"""Time samples per demonstration after resampling."""

DELTA = 0.3
"""Weight box margin: |c_i| <= p_i,max (1 + delta)."""
