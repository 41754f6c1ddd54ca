"""Activation dynamics of He, Levine & Loeb (1991) as used in gait2d.

``da/dt = (u - a) (c1 u + c2)``, ``c2 = 1/Tdeact``, ``c1 = 1/Tact - c2``.
Time constants: 50/60 ms in the gait2d manual, 10/30 ms in gait2dc_par.xls.
The form needs ``Tdeact >= Tact``; then ``da/dt`` has time constant ``Tact`` at
``u = 1`` and ``Tdeact`` at ``u = 0``.
"""

from __future__ import annotations


def activation_rate(excitation, activation, activation_time=0.01, deactivation_time=0.03):
    """Rate of change of the active state, 1/s.

    Parameters
    ----------
    excitation : neural excitation ``u`` (0..1).
    activation : active state ``a`` (0..1).
    activation_time, deactivation_time : Tact, Tdeact in s.
    """
    c2 = 1.0 / deactivation_time
    c1 = 1.0 / activation_time - c2
    return (excitation - activation) * (c1 * excitation + c2)
