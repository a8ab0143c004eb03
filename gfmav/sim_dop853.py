"""The built-in integrator of :func:`gfmav.sim.simulate`: a lean DOP853 loop (:func:`dop853`)
with the error norm, step control and initial step of ``scipy.integrate.solve_ivp``, its
7th-order dense output evaluated in batches at the sample times.

Imports numpy and the standard library only: it knows nothing of the closed loop, whose
right-hand side it is handed; :mod:`gfmav.sim` imports it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np

# The Dormand-Prince 8(5,3) pair and its 7th-order dense output, as published with the
# code DOP853 of E. Hairer, S. P. Nørsett and G. Wanner, "Solving Ordinary Differential
# Equations I: Nonstiff Problems", 2nd ed., Springer 1993, Sec. II.10.
_C = np.array([
    0.0, 0.526001519587677318785587544488e-01, 0.789002279381515978178381316732e-01,
    0.118350341907227396726757197510, 0.281649658092772603273242802490,
    0.333333333333333333333333333333, 0.25, 0.307692307692307692307692307692,
    0.651282051282051282051282051282, 0.6, 0.857142857142857142857142857142, 1.0, 1.0,
    0.1, 0.2, 0.777777777777777777777777777778])
_A = np.zeros((16, 16))
for _row, _entries in {
    1: {0: 5.26001519587677318785587544488e-2},
    2: {0: 1.97250569845378994544595329183e-2, 1: 5.91751709536136983633785987549e-2},
    3: {0: 2.95875854768068491816892993775e-2, 2: 8.87627564304205475450678981324e-2},
    4: {0: 2.41365134159266685502369798665e-1, 2: -8.84549479328286085344864962717e-1,
        3: 9.24834003261792003115737966543e-1},
    5: {0: 3.7037037037037037037037037037e-2, 3: 1.70828608729473871279604482173e-1,
        4: 1.25467687566822425016691814123e-1},
    6: {0: 3.7109375e-2, 3: 1.70252211019544039314978060272e-1,
        4: 6.02165389804559606850219397283e-2, 5: -1.7578125e-2},
    7: {0: 3.70920001185047927108779319836e-2, 3: 1.70383925712239993810214054705e-1,
        4: 1.07262030446373284651809199168e-1, 5: -1.53194377486244017527936158236e-2,
        6: 8.27378916381402288758473766002e-3},
    8: {0: 6.24110958716075717114429577812e-1, 3: -3.36089262944694129406857109825,
        4: -8.68219346841726006818189891453e-1, 5: 2.75920996994467083049415600797e1,
        6: 2.01540675504778934086186788979e1, 7: -4.34898841810699588477366255144e1},
    9: {0: 4.77662536438264365890433908527e-1, 3: -2.48811461997166764192642586468,
        4: -5.90290826836842996371446475743e-1, 5: 2.12300514481811942347288949897e1,
        6: 1.52792336328824235832596922938e1, 7: -3.32882109689848629194453265587e1,
        8: -2.03312017085086261358222928593e-2},
    10: {0: -9.3714243008598732571704021658e-1, 3: 5.18637242884406370830023853209,
         4: 1.09143734899672957818500254654, 5: -8.14978701074692612513997267357,
         6: -1.85200656599969598641566180701e1, 7: 2.27394870993505042818970056734e1,
         8: 2.49360555267965238987089396762, 9: -3.0467644718982195003823669022},
    11: {0: 2.27331014751653820792359768449, 3: -1.05344954667372501984066689879e1,
         4: -2.00087205822486249909675718444, 5: -1.79589318631187989172765950534e1,
         6: 2.79488845294199600508499808837e1, 7: -2.85899827713502369474065508674,
         8: -8.87285693353062954433549289258, 9: 1.23605671757943030647266201528e1,
         10: 6.43392746015763530355970484046e-1},
    12: {0: 5.42937341165687622380535766363e-2, 5: 4.45031289275240888144113950566,
         6: 1.89151789931450038304281599044, 7: -5.8012039600105847814672114227,
         8: 3.1116436695781989440891606237e-1, 9: -1.52160949662516078556178806805e-1,
         10: 2.01365400804030348374776537501e-1, 11: 4.47106157277725905176885569043e-2},
    13: {0: 5.61675022830479523392909219681e-2, 6: 2.53500210216624811088794765333e-1,
         7: -2.46239037470802489917441475441e-1, 8: -1.24191423263816360469010140626e-1,
         9: 1.5329179827876569731206322685e-1, 10: 8.20105229563468988491666602057e-3,
         11: 7.56789766054569976138603589584e-3, 12: -8.298e-3},
    14: {0: 3.18346481635021405060768473261e-2, 5: 2.83009096723667755288322961402e-2,
         6: 5.35419883074385676223797384372e-2, 7: -5.49237485713909884646569340306e-2,
         10: -1.08347328697249322858509316994e-4, 11: 3.82571090835658412954920192323e-4,
         12: -3.40465008687404560802977114492e-4, 13: 1.41312443674632500278074618366e-1},
    15: {0: -4.28896301583791923408573538692e-1, 5: -4.69762141536116384314449447206,
         6: 7.68342119606259904184240953878, 7: 4.06898981839711007970213554331,
         8: 3.56727187455281109270669543021e-1, 12: -1.39902416515901462129418009734e-3,
         13: 2.9475147891527723389556272149, 14: -9.15095847217987001081870187138},
}.items():
    for _col, _v in _entries.items():
        _A[_row, _col] = _v
_B = _A[12, :12].copy()
_E3 = np.zeros(13)
_E3[:12] = _B
_E3[0] -= 0.244094488188976377952755905512
_E3[8] -= 0.733846688281611857341361741547
_E3[11] -= 0.220588235294117647058823529412e-1
_E5 = np.zeros(13)
_E5[[0, 5, 6, 7, 8, 9, 10, 11]] = [
    0.1312004499419488073250102996e-1, -0.1225156446376204440720569753e+1,
    -0.4957589496572501915214079952, 0.1664377182454986536961530415e+1,
    -0.3503288487499736816886487290, 0.3341791187130174790297318841,
    0.8192320648511571246570742613e-1, -0.2235530786388629525884427845e-1]
_E35 = np.stack([_E5, _E3])
_D = np.zeros((4, 16))
for _k, _entries in enumerate([
    {0: -0.84289382761090128651353491142e+1, 5: 0.56671495351937776962531783590,
     6: -0.30689499459498916912797304727e+1, 7: 0.23846676565120698287728149680e+1,
     8: 0.21170345824450282767155149946e+1, 9: -0.87139158377797299206789907490,
     10: 0.22404374302607882758541771650e+1, 11: 0.63157877876946881815570249290,
     12: -0.88990336451333310820698117400e-1, 13: 0.18148505520854727256656404962e+2,
     14: -0.91946323924783554000451984436e+1, 15: -0.44360363875948939664310572000e+1},
    {0: 0.10427508642579134603413151009e+2, 5: 0.24228349177525818288430175319e+3,
     6: 0.16520045171727028198505394887e+3, 7: -0.37454675472269020279518312152e+3,
     8: -0.22113666853125306036270938578e+2, 9: 0.77334326684722638389603898808e+1,
     10: -0.30674084731089398182061213626e+2, 11: -0.93321305264302278729567221706e+1,
     12: 0.15697238121770843886131091075e+2, 13: -0.31139403219565177677282850411e+2,
     14: -0.93529243588444783865713862664e+1, 15: 0.35816841486394083752465898540e+2},
    {0: 0.19985053242002433820987653617e+2, 5: -0.38703730874935176555105901742e+3,
     6: -0.18917813819516756882830838328e+3, 7: 0.52780815920542364900561016686e+3,
     8: -0.11573902539959630126141871134e+2, 9: 0.68812326946963000169666922661e+1,
     10: -0.10006050966910838403183860980e+1, 11: 0.77771377980534432092869265740,
     12: -0.27782057523535084065932004339e+1, 13: -0.60196695231264120758267380846e+2,
     14: 0.84320405506677161018159903784e+2, 15: 0.11992291136182789328035130030e+2},
    {0: -0.25693933462703749003312586129e+2, 5: -0.15418974869023643374053993627e+3,
     6: -0.23152937917604549567536039109e+3, 7: 0.35763911791061412378285349910e+3,
     8: 0.93405324183624310003907691704e+2, 9: -0.37458323136451633156875139351e+2,
     10: 0.10409964950896230045147246184e+3, 11: 0.29840293426660503123344363579e+2,
     12: -0.43533456590011143754432175058e+2, 13: 0.96324553959188282948394950600e+2,
     14: -0.39177261675615439165231486172e+2, 15: -0.14972683625798562581422125276e+3},
]):
    for _col, _v in _entries.items():
        _D[_k, _col] = _v
del _row, _col, _v, _k, _entries

# step-size control of scipy.integrate.solve_ivp's RK methods (Hairer et al., Sec. II.4)
_SAFETY, _MIN_FACTOR, _MAX_FACTOR = 0.9, 0.2, 10.0
_EXPONENT = -1.0 / 8.0  # error estimator of order 7


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.einsum("i,i->", x, x) / x.size))


BLAS_BELOW = 4096
"""State size below which the stepper's linear combinations go to BLAS; above, numpy's own
loops, which are as fast there and do not compete for cores with other processes."""


_DENSE_BUFFER_BYTES = 16 << 20


def _dense_eval(pending: list, t_eval: np.ndarray, out: np.ndarray) -> None:
    """Evaluate the buffered dense outputs ``(i, j, t_old, h, F)`` of several steps at their
    samples ``t_eval[i:j]`` at once: ``y = y_old + x(F0 + (1−x)(F1 + x(F2 + …)))``."""
    if not pending:
        return
    i0, j1 = pending[0][0], pending[-1][1]
    step = np.concatenate([np.full(j - i, k) for k, (i, j, _, _, _) in enumerate(pending)])
    t_old = np.array([p[2] for p in pending])[step]
    h = np.array([p[3] for p in pending])[step]
    x = ((t_eval[i0:j1] - t_old) / h)[:, None]
    F = np.stack([p[4] for p in pending])  # (steps, 8, n)
    ye = F[step, 6].copy()
    ye *= x
    for k in range(5, -1, -1):
        ye += F[step, k]
        ye *= x if k % 2 == 0 else 1 - x
    ye += F[step, 7]
    out[i0:j1] = ye


def _einsum_dot(a, b):
    return np.einsum("i,i->", a, b)


def _einsum_vm(a, K, out=None):
    """``a @ K`` for a vector or matrix ``a`` and a wide ``K``, without BLAS."""
    return np.einsum("...i,ij->...j", a, K, out=out)


@dataclass
class Dop853Result:
    """What :func:`dop853` returns."""

    y: np.ndarray
    """(T, n) solution at the requested times."""
    nfev: int
    nsteps: int
    nrejected: int


def dop853(fun, t0: float, y0: np.ndarray, t_eval: np.ndarray, rtol: float, atol: float,
           prepare=None, progress=None, max_step: float = math.inf) -> Dop853Result:
    """Integrate ``y' = fun(t, y)`` from ``t0`` to ``t_eval[-1]`` with DOP853 and return the
    solution at the increasing times ``t_eval`` (within ``[t0, t_eval[-1]]``).

    The error norm, the step-size controller and the initial step are those of
    ``scipy.integrate.solve_ivp(method="DOP853")``, so both take the same steps; samples come
    from the 7th-order dense output of each step that contains them.

    Parameters
    ----------
    prepare : callable(ts) or None
        Called before the stages of each attempted step with the 16 stage times.
    progress : callable(t) or None
        Called with the time reached after each accepted step.

    Raises
    ------
    RuntimeError
        When the step size falls below the resolution of ``t``.
    """
    y = np.array(y0, dtype=float)
    n = y.size
    t_eval = np.asarray(t_eval, dtype=float)
    t_end = float(t_eval[-1])
    t = float(t0)
    out = np.empty((len(t_eval), n))
    nfev = nsteps = nrejected = 0
    i_eval = int(np.searchsorted(t_eval, t, side="left"))
    if i_eval < len(t_eval) and t_eval[i_eval] == t:
        out[i_eval] = y
        i_eval += 1
    f = fun(t, y)
    nfev += 1

    # initial step (Hairer et al., Sec. II.4, as in solve_ivp)
    scale = atol + np.abs(y) * rtol
    d0, d1 = _rms(y / scale), _rms(f / scale)
    h0 = 1e-6 if d0 < 1e-5 or d1 < 1e-5 else 0.01 * d0 / d1
    h0 = min(h0, t_end - t)
    f1 = fun(t + h0, y + h0 * f)
    nfev += 1
    d2 = _rms((f1 - f) / scale) / h0
    h1 = max(1e-6, h0 * 1e-3) if d1 <= 1e-15 and d2 <= 1e-15 else (0.01 / max(d1, d2)) ** (1 / 8)
    h_abs = min(100 * h0, h1, t_end - t, max_step)

    small = n < BLAS_BELOW
    combine = np.dot if small else _einsum_vm
    sq = np.dot if small else _einsum_dot
    c_stage = _C.tolist()
    t_list = t_eval.tolist()
    K = np.empty((16, n))
    Ah = np.empty((16, 16))
    rows = [Ah[s, :s] for s in range(16)]
    Ks = [K[:s] for s in range(16)]
    dy = np.empty(n)
    ys = np.empty(n)
    pending, pending_bytes = [], 0
    while t < t_end:
        min_step = 10 * abs(math.nextafter(t, math.inf) - t)
        h_abs = min(h_abs, max_step)
        if h_abs < min_step:
            h_abs = min_step
        rejected = False
        while True:
            if h_abs < min_step:
                raise RuntimeError(f"step size too small at t = {t:.6g}")
            t_new = t + h_abs
            if t_new > t_end:
                t_new = t_end
            h = t_new - t
            h_abs = abs(h)
            ts = [t + c * h for c in c_stage]
            if prepare is not None:
                prepare(np.array(ts))
            np.multiply(_A, h, out=Ah)
            K[0] = f
            for s in range(1, 12):
                combine(rows[s], Ks[s], out=dy)
                np.add(y, dy, out=ys)
                K[s] = fun(ts[s], ys)
            combine(rows[12], Ks[12], out=dy)
            y_new = y + dy
            f_new = fun(t + h, y_new)
            K[12] = f_new
            nfev += 12
            scale = atol + np.maximum(np.abs(y), np.abs(y_new)) * rtol
            err5, err3 = combine(_E35, K[:13]) / scale
            e5, e3 = float(sq(err5, err5)), float(sq(err3, err3))
            if e5 == 0 and e3 == 0:
                err = 0.0
            else:
                err = h_abs * e5 / math.sqrt((e5 + 0.01 * e3) * n)
            if err < 1:
                factor = _MAX_FACTOR if err == 0 else min(_MAX_FACTOR, _SAFETY * err ** _EXPONENT)
                if rejected:
                    factor = min(1.0, factor)
                h_abs *= factor
                break
            h_abs *= max(_MIN_FACTOR, _SAFETY * err ** _EXPONENT)
            rejected = True
            nrejected += 1
        nsteps += 1
        j = bisect.bisect_right(t_list, t_new, i_eval)
        if j > i_eval:
            for s in range(13, 16):
                combine(rows[s], Ks[s], out=dy)
                np.add(y, dy, out=ys)
                K[s] = fun(ts[s], ys)
            nfev += 3
            # the interpolant of this step (Hairer et al., Sec. II.6); evaluated in batches
            F = np.empty((8, n))
            dY = np.subtract(y_new, y, out=F[0])
            np.subtract(h * f, dY, out=F[1])
            np.subtract(2 * dY, h * (f_new + f), out=F[2])
            F[3:7] = h * combine(_D, K)
            F[7] = y
            pending.append((i_eval, j, t, h, F))
            pending_bytes += F.nbytes
            if pending_bytes > _DENSE_BUFFER_BYTES:
                _dense_eval(pending, t_eval, out)
                pending, pending_bytes = [], 0
            i_eval = j
        t, y, f = t_new, y_new, f_new
        if progress is not None:
            progress(t)
    _dense_eval(pending, t_eval, out)
    return Dop853Result(y=out, nfev=nfev, nsteps=nsteps, nrejected=nrejected)
