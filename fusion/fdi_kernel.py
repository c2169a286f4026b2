"""The numba kernel of the channel monitors of fusion/fdi.py (docs/fdi.md §2–3).

Imported on first use only (it loads numba). ``fdi_run`` walks a block row by
row; every piece of state lives in the arrays passed in, so consecutive blocks
give the bits of one long block. Mask bits and statistics columns are those of
fusion/fdi.py.
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic


@njit(cache=True)
def _middle(a, m):
    """Order statistics k−1, k, k+1 of a[:m], k = m // 2 (:func:`_around`)."""
    return _around(a, m, m // 2)


@njit(cache=True)
def _around(a, m, k):
    """Order statistics k−1, k, k+1 of a[:m]: a quickselect in place whose
    partition step (Lomuto's, the last element as pivot) moves values by selects, not branches,
    so the random order of a row's channels costs no mispredicted jumps; then the neighbours on
    either side of k (an end without a neighbour repeats a[k])."""
    lo, hi = 0, m - 1
    while lo < hi:
        p = a[hi]
        store = lo
        for i in range(lo, hi):
            x = a[i]
            t = a[store]
            small = x < p
            a[i] = t if small else x
            a[store] = x if small else t
            store += small
        a[hi] = a[store]
        a[store] = p
        if store == k:
            break
        if k < store:
            hi = store - 1
        else:
            lo = store + 1
    mid = a[k]
    below = a[k - 1] if k >= 1 else mid
    for q in range(0, k - 1):
        below = max(below, a[q])
    above = a[k + 1] if k + 1 < m else mid
    for q in range(k + 2, m):
        above = min(above, a[q])
    return below, mid, above


@njit(cache=True)
def _keep_between(a, m, lo, hi, out):
    """How many of a[:m] lie below lo, and those within [lo, hi] copied to out in order (by selects:
    every value is stored, the count moves on only past the kept ones); returns (below, kept)."""
    below = 0
    kept = 0
    for i in range(m):
        x = a[i]
        below += x < lo
        out[kept] = x
        kept += (x >= lo) & (x <= hi)
    return below, kept


@njit(cache=True)
def _middle_near(a, m, guess, width, cand):
    """:func:`_middle` of a[:m] (the same values), from the values within guess ± width when they
    hold the three middle ranks (one pass that counts the values below and keeps those inside,
    in cand, then the selection among them); otherwise from all of a. Returns the statistics and
    whether the window held them."""
    k = m // 2
    below, kept = _keep_between(a, m, guess - width, guess + width, cand)
    if below <= k - 1 and below + kept >= k + 2:
        b, md, ab = _around(cand, kept, k - below)
        return b, md, ab, True
    b, md, ab = _around(a, m, k)
    return b, md, ab, False


@njit(cache=True)
def _leave_one_out(v, member, m, below, mid, above):
    """The median of the consensus set without the value v (when v is a member of it). Which
    side of the median v lies on is random from channel to channel, so the choice is made by
    selects, not jumps."""
    if not member:
        return mid if m % 2 == 1 else 0.5 * (below + mid)
    if m % 2 == 1:
        out = 0.5 * (below + above)
        out = 0.5 * (below + mid) if v > mid else out
        return 0.5 * (mid + above) if v < mid else out
    return mid if v <= below else below


@njit(cache=True)
def scale_difference(cov_rl, cov_ml, var_l, n):
    """ε = cov(r, m_lag)/cov(m, m_lag) of a unit-variance residual r on the consensus m with the
    consensus of some rows before (m_lag) as the instrument, over n rows. 0 unless a common rate
    dominates the consensus (cov(m, m_lag) ≥ var(m_lag)/2: without one the instrument is weak
    and ε·Ω is below the noise anyway) and ε stands beyond 3 of its standard errors
    √var(m_lag)/(√n·cov(m, m_lag)) (docs/fdi.md §2)."""
    if var_l <= 0.0 or cov_ml < 0.5 * var_l:
        return 0.0
    eps = cov_rl / cov_ml
    if eps * eps * n * cov_ml * cov_ml < 9.0 * var_l:
        return 0.0
    return eps


@njit(cache=True)
def _iv_line(r, m, m_lag, sel):
    """r ≈ a + ε·(m − mean m_lag) over the rows ``sel`` (r, m in units of the residual's spread,
    m_lag the consensus some rows before, NaN where there was none): (a, ε, mean m_lag,
    cov(m, m_lag), var(m_lag)), ε as the monitor takes it (:func:`scale_difference`)."""
    n = r.shape[0]
    sa = 0.0
    ns = 0
    sm = 0.0
    sr = 0.0
    sl = 0.0
    npair = 0
    for i in range(n):
        if sel[i]:
            sa += r[i]
            ns += 1
            if m_lag[i] == m_lag[i]:
                sr += r[i]
                sm += m[i]
                sl += m_lag[i]
                npair += 1
    a = sa / ns
    if npair < 8:
        mm = 0.0
        for i in range(n):
            if sel[i]:
                mm += m[i]
        return a, 0.0, mm / ns, 0.0, 0.0
    mr, mp, mm = sr / npair, sm / npair, sl / npair
    cm = 0.0
    vl = 0.0
    crl = 0.0
    for i in range(n):
        if sel[i] and m_lag[i] == m_lag[i]:
            lc = m_lag[i] - mm
            cm += (m[i] - mp) * lc
            vl += lc * lc
            crl += (r[i] - mr) * lc
    cm /= npair
    vl /= npair
    crl /= npair
    return a, scale_difference(crl, cm, vl, npair), mm, cm, vl


@njit(cache=True)
def _select(a, lo, hi, k):
    """a[k] once a[lo:hi + 1] is put in place so that no value before k is above it and none after
    it below (Hoare's partition about the value at k, as in Wirth's selection: equal values stop
    both scans, so ties and constant runs cost no more than distinct values)."""
    while lo < hi:
        x = a[k]
        i, j = lo, hi
        while i <= j:
            while a[i] < x:
                i += 1
            while x < a[j]:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if j < k:
            lo = i
        if k < i:
            hi = j
    return a[k]


@njit(cache=True)
def _median(a, m, b, sample):
    """np.median of a[:m] (no NaN; the mean of the two middle values of an even count), exactly,
    by selection. a[:m] and b[:m] are scratch. While more than 512 values are left, two order
    statistics of 128 evenly spaced ones bracket the middle ranks (18 sample ranks, about 3
    standard errors, either side): one pass counts the values below the bracket and keeps those
    inside it (about 30 %, in order); a bracket that misses the middle (or keeps everything, as
    on a run of ties) leaves the values as they were for the plain selection."""
    k1 = m // 2
    k0 = k1 - 1 if m % 2 == 0 else k1
    src, dst = a, b
    s = sample.shape[0]
    while m > 4 * s:
        for q in range(s):
            sample[q] = src[(q * m) // s]
        ra = max(0, (k0 * s) // m - 18)
        rb = min(s - 1, (k1 * s) // m + 18)
        p_lo = _select(sample, 0, s - 1, ra)
        p_hi = _select(sample, ra, s - 1, rb)
        below, kept = _keep_between(src, m, p_lo, p_hi, dst)
        if below > k0 or below + kept <= k1 or kept == m:
            break
        k0 -= below
        k1 -= below
        m = kept
        src, dst = dst, src
    v1 = _select(src, 0, m - 1, k1)
    if k0 == k1:
        return v1
    v0 = src[0]
    for i in range(1, k1):
        v0 = max(v0, src[i])
    return (v0 + v1) / 2


@njit(cache=True)
def _mad(x, m, a, b, sample):
    """Median absolute deviation from the median of x[:m], and the median (a, b, sample: scratch)."""
    a[:m] = x[:m]
    med = _median(a, m, b, sample)
    for i in range(m):
        a[i] = abs(x[i] - med)
    return _median(a, m, b, sample), med


@njit(cache=True)
def channel_levels(y, valid, grp, count, mids, lag, mad_scale, trim, kappa_block, sub_rows):
    """Per channel, from its samples y and their consensus over the calibration rows (the row
    statistics of :func:`consensus_rows`, with ``grp`` the axis of each channel, −1 for none; y and
    valid in either layout, read column by column: Fortran order reads them in place): the rows
    behind it, σ (the RMS of the residual within ``trim`` MAD-sigmas of its line, blind to
    spikes), the running means the monitor starts from (r, m_lag, m·m_lag, r·m_lag, m_lag², raw
    units), the long-run variance factor and excess kurtosis (NaN where there are too few
    rows), the finite residuals, the variance of the residual's means over blocks of
    ``sub_rows`` rows (:func:`block_mean_variance`), and the repeat counts of
    :func:`_repeats`. The line (offset and scale difference against the consensus, with the
    consensus ``lag`` rows before as the instrument) is fitted on all rows, then on those within
    ``trim`` MAD-sigmas of the first. The working columns are allocated once for all channels
    (no array of the calibration's size is made: a fresh one costs more in page faults than the
    arithmetic on it)."""
    n, c = y.shape
    rows = np.zeros(c, np.int64)
    finite = np.zeros(c, np.int64)
    sigma = np.full(c, np.nan)
    moments = np.zeros((5, c))
    kappa = np.full(c, np.nan)
    excess = np.full(c, np.nan)
    bvar = np.full(c, np.nan)
    reps = np.zeros(c, np.int64)
    pairs = np.zeros(c, np.int64)
    cons = np.empty(n)
    col = np.empty(n)
    rn = np.empty(n)
    mn = np.empty(n)
    ln = np.empty(n)
    dev = np.empty(n)
    wa = np.empty(n)
    wb = np.empty(n)
    idx = np.empty(n, np.int64)
    means = np.empty(max(1, n // max(sub_rows, 1)))
    sample = np.empty(128)
    keep = np.empty(n, np.bool_)
    every = np.ones(n, np.bool_)
    for j in range(c):
        reps[j], pairs[j] = _repeats(y, valid, j)
        _column_consensus(y, valid, j, grp[j], count, mids, cons)
        ns = 0
        for i in range(n):
            x = y[i, j] - cons[i]
            if np.isfinite(x):
                col[ns] = x
                mn[ns] = cons[i]
                ln[ns] = cons[i - lag] if i >= lag else np.nan
                idx[ns] = i
                ns += 1
        finite[j] = ns
        if sub_rows > 1:
            bvar[j] = _block_var(col, idx, ns, sub_rows, n // sub_rows, means)
        if ns < 8:
            continue
        rows[j] = ns
        # the line in units of the residual's spread (the 3 standard errors of ε assume them)
        d, _ = _mad(col, ns, wa, wb, sample)
        s_pre = mad_scale * d
        if not s_pre > 0:
            s_pre = 1.0
        for i in range(ns):
            rn[i] = col[i] / s_pre
            mn[i] = mn[i] / s_pre
            ln[i] = ln[i] / s_pre
        a, eps, mm, cm, vl = _iv_line(rn[:ns], mn[:ns], ln[:ns], every[:ns])
        for i in range(ns):
            dev[i] = col[i] - s_pre * (a + eps * (mn[i] - mm))
        d, md = _mad(dev, ns, wa, wb, sample)
        s0 = mad_scale * d
        nk = 0
        for i in range(ns):
            keep[i] = abs(dev[i] - md) <= trim * s0 if s0 > 0 else True
            nk += keep[i]
        if nk >= 8:
            a, eps, mm, cm, vl = _iv_line(rn[:ns], mn[:ns], ln[:ns], keep[:ns])
        acc = 0.0
        for i in range(ns):
            dev[i] = col[i] - s_pre * (a + eps * (mn[i] - mm))
            if keep[i]:
                acc += dev[i] * dev[i]
        # The residual against a median is not normal near 0 (the middle channels set the
        # median), so the MAD alone underestimates its spread; the RMS of the samples within
        # trim MAD-sigmas is consistent and still blind to spikes.
        sigma[j] = np.sqrt(acc / nk) if nk else 0.0
        a, mm, cm, vl = a * s_pre, mm * s_pre, cm * s_pre * s_pre, vl * s_pre * s_pre
        moments[0, j] = a
        moments[1, j] = mm
        moments[2, j] = cm + mm * mm
        moments[3, j] = a * mm + eps * cm
        moments[4, j] = vl + mm * mm
        b = min(kappa_block, ns // 20)
        if b >= 2 and sigma[j] > 0:
            nb = ns // b
            acc = 0.0
            for q in range(nb):
                t = 0.0
                for i in range(q * b, (q + 1) * b):
                    t += min(max(dev[i], -trim * s0), trim * s0)
                t /= b
                acc += t * t
            kappa[j] = b * (acc / nb) / (sigma[j] * sigma[j])
            acc = 0.0
            for i in range(ns):
                if keep[i]:
                    z = dev[i] / sigma[j]
                    z2 = z * z
                    acc += z2 * z2
            excess[j] = acc / nk - 3.0
    return rows, sigma, moments, kappa, excess, finite, bvar, reps, pairs


@njit(cache=True)
def _block_var(vals, idx, m, rows, nb, means):
    """The variance (ddof 1) of the means of vals[:m] (taken at the increasing rows idx[:m]) over
    the blocks of ``rows`` rows among the first nb (blocks with none left out; NaN with fewer than
    two); means: scratch of nb."""
    nm = 0
    q_cur = -1
    t = 0.0
    cnt = 0
    for i in range(m):
        q = idx[i] // rows
        if q >= nb:
            break
        if q != q_cur:
            if cnt > 0:
                means[nm] = t / cnt
                nm += 1
            q_cur = q
            t = 0.0
            cnt = 0
        t += vals[i]
        cnt += 1
    if cnt > 0:
        means[nm] = t / cnt
        nm += 1
    if nm < 2:
        return np.nan
    mu = 0.0
    for q in range(nm):
        mu += means[q]
    mu /= nm
    v = 0.0
    for q in range(nm):
        v += (means[q] - mu) * (means[q] - mu)
    return v / (nm - 1)


@njit(cache=True)
def block_mean_variance(r, rows):
    """Per column of r (NaN where invalid): the variance (ddof 1) of the means of its valid samples
    in consecutive blocks of ``rows`` rows (blocks with none left out; NaN with fewer than two)."""
    n, c = r.shape
    out = np.full(c, np.nan)
    vals = np.empty(n)
    idx = np.empty(n, np.int64)
    means = np.empty(max(1, n // rows))
    for j in range(c):
        m = 0
        for i in range(n):
            if r[i, j] == r[i, j]:
                vals[m] = r[i, j]
                idx[m] = i
                m += 1
        out[j] = _block_var(vals, idx, m, rows, n // rows, means)
    return out


@njit(cache=True)
def _repeats(y, valid, j):
    """Column j's pairs of consecutive valid samples (invalid ones skipped) and how many of them
    repeat the same value."""
    reps = 0
    pairs = 0
    last = 0.0
    seen = False
    for k in range(y.shape[0]):
        if valid[k, j]:
            if seen:
                pairs += 1
                reps += y[k, j] == last
            last = y[k, j]
            seen = True
    return reps, pairs


@njit(cache=True)
def row_consensus(y, k, valid, excl, gidx, g0, g1, scratch, cons):
    """Each channel's consensus in row k of the group gidx[g0:g1]: the median of the other valid
    channels in use (of all valid ones when fewer than 3 are in use); NaN without 3 of them."""
    m = 0
    for q in range(g0, g1):
        c = gidx[q]
        if valid[k, c] and not excl[c]:
            scratch[m] = y[k, c]
            m += 1
    every = m < 3
    if every:
        m = 0
        for q in range(g0, g1):
            c = gidx[q]
            if valid[k, c]:
                scratch[m] = y[k, c]
                m += 1
    if m < 3:
        for q in range(g0, g1):
            cons[gidx[q]] = np.nan
        return False
    below, mid, above = _middle(scratch, m)
    for q in range(g0, g1):
        c = gidx[q]
        member = valid[k, c] and (every or not excl[c])
        cons[c] = _leave_one_out(y[k, c], member, m, below, mid, above)
    return True


@njit(cache=True)
def consensus(y, valid, gidx, gstart):
    """The leave-one-out consensus of every sample (no channel excluded), NaN where there is none."""
    n, c = y.shape
    out = np.empty((n, c))
    scratch = np.empty(c)
    cons = np.empty(c)
    excl = np.zeros(c, np.bool_)
    for k in range(n):
        for g in range(gstart.shape[0] - 1):
            row_consensus(y, k, valid, excl, gidx, gstart[g], gstart[g + 1], scratch, cons)
        out[k] = cons
    return out


@njit(cache=True)
def consensus_rows(y, valid, gidx, gstart):
    """Per axis g and row k: the valid channels in it (count[g, k]) and, with 3 or more, the
    order statistics below, mid, above of :func:`_middle` (mids[:, g, k]; NaN otherwise), from
    which :func:`_column_consensus` gives each sample's leave-one-out consensus (no channel excluded:
    row_consensus's values). The rows are taken in tiles of 32, copied into row-ordered buffers
    first (the medians gather along rows, a Fortran-ordered block's values lie along columns)."""
    n, c = y.shape
    ng = gstart.shape[0] - 1
    count = np.zeros((ng, n), np.int64)
    mids = np.full((3, ng, n), np.nan)
    scratch = np.empty(c)
    cand = np.empty(c)
    guess = np.full(ng, np.nan)
    width = np.zeros(ng)
    T = 32
    yt = np.empty((T, c))
    vt = np.empty((T, c), np.bool_)
    for k0 in range(0, n, T):
        nt = min(T, n - k0)
        for j in range(c):
            for t in range(nt):
                yt[t, j] = y[k0 + t, j]
                vt[t, j] = valid[k0 + t, j]
        for t in range(nt):
            for g in range(ng):
                nv = 0
                for q in range(gstart[g], gstart[g + 1]):
                    j = gidx[q]
                    if vt[t, j]:
                        scratch[nv] = yt[t, j]
                        nv += 1
                count[g, k0 + t] = nv
                if nv >= 3:
                    # the axis' last median ± a width that grows after a miss and shrinks while
                    # the window holds (about 1 row in 20 misses): the selection runs on a
                    # third of the values or so, with the same result
                    below, mid, above, hit = _middle_near(scratch, nv, guess[g], width[g], cand)
                    if hit:
                        width[g] *= 0.97
                    else:
                        width[g] = max(1.6 * width[g], 4.0 * (above - below))
                    guess[g] = mid
                    mids[0, g, k0 + t] = below
                    mids[1, g, k0 + t] = mid
                    mids[2, g, k0 + t] = above
    return count, mids


@njit(cache=True)
def _consensus_of(v, ok, count, below, mid, above):
    """The leave-one-out consensus of a sample v (ok: valid) in a row of ``count`` valid channels
    of its axis with the order statistics below, mid, above; NaN where the sample is invalid or
    the row has fewer than 3 valid channels. (Scalars only: no array is passed per sample.)"""
    if not ok or count < 3:
        return np.nan
    return _leave_one_out(v, True, count, below, mid, above)


@njit(cache=True)
def _column_consensus(y, valid, j, g, count, mids, out):
    """out[k] = the consensus of sample (k, j) of axis g (−1: none) for every row k."""
    if g < 0:
        out[:] = np.nan
        return
    for k in range(y.shape[0]):
        out[k] = _consensus_of(y[k, j], valid[k, j], count[g, k], mids[0, g, k], mids[1, g, k], mids[2, g, k])


@njit(cache=True)
def consensus_columns(y, valid, gidx, gstart, grp):
    """The leave-one-out consensus m of every valid sample (no channel excluded) and its residual
    y − m, as [channels, rows] arrays (each channel's rows contiguous: their transposes are the
    [rows, channels] arrays in Fortran order); NaN where the sample is invalid or has none.
    ``grp``: each channel's axis (−1: none)."""
    n, c = y.shape
    count, mids = consensus_rows(y, valid, gidx, gstart)
    r = np.empty((c, n))
    m = np.empty((c, n))
    for j in range(c):
        _column_consensus(y, valid, j, grp[j], count, mids, m[j])
        for k in range(n):
            r[j, k] = y[k, j] - m[j, k]
    return r, m


@njit(cache=True)
def fdi_run(y, valid, stale, gidx, gstart, inv_sigma, inv_sqrt_kappa, stuck_run, noise_hi,
            noise_lo, nu, h, spike_k, spike_count, spike_rows, noise_rows, dead_rows, readmit_rows,
            ref_rows, arm_rows, row0, excl, reason, healthy, cp, cn, reg, offn, lagbuf, rep, last, dead,
            ring, ringpos, ws, ws2, wn, noise_flag, stats, mask):
    """Monitor the rows of a block; returns the number of exclusions and re-admissions in it."""
    n = y.shape[0]
    ng = gstart.shape[0] - 1
    scratch = np.empty(y.shape[1])
    cons = np.empty(y.shape[1])
    changes = 0
    inv_ref = 1.0 / ref_rows  # the weight of the exponential means, once offn reaches ref_rows
    for k in range(n):
        row = row0 + k
        window_end = (row + 1) % noise_rows == 0
        lagpos = row % lagbuf.shape[1]
        for g in range(ng):
            have = row_consensus(y, k, valid, excl, gidx, gstart[g], gstart[g + 1], scratch, cons)
            for q in range(gstart[g], gstart[g + 1]):
                c = gidx[q]
                alarm = 0
                outlier = False
                ok = valid[k, c]
                # DEAD: flagged or non-finite samples in a row
                if ok:
                    dead[c] = 0
                else:
                    dead[c] += 1
                    if dead[c] >= dead_rows:
                        alarm |= 1
                # STUCK: the same value again (or the driver says so)
                if ok and (y[k, c] == last[c] or stale[k, c]):
                    rep[c] += 1
                elif ok:
                    rep[c] = 0
                if ok:
                    last[c] = y[k, c]
                if rep[c] + 1 >= stuck_run[c]:
                    alarm |= 2
                ml = lagbuf[c, lagpos]  # the consensus of this channel lag rows ago (σ units), or NaN
                lagbuf[c, lagpos] = np.nan
                if ok and have:  # (a valid sample of a row with a consensus has one)
                    # residual against the consensus, less the channel's learnt offset and
                    # scale difference: r ≈ a_r + ε·(m − a_m). ε = cov(r, m_lag)/cov(m, m_lag)
                    # with the consensus of lag rows before as the instrument: the consensus of
                    # this row carries the other channels' noise, which enters r with the
                    # opposite sign, so a regression on it would find ε ≈ −var(noise)/var(m)
                    # on a channel of no scale difference (docs/fdi.md §2)
                    sr = (y[k, c] - cons[c]) * inv_sigma[c]
                    ms = cons[c] * inv_sigma[c]
                    lagbuf[c, lagpos] = ms
                    eps = scale_difference(reg[3, c] - reg[0, c] * reg[1, c], reg[2, c] - reg[1, c] * reg[1, c],
                                           reg[4, c] - reg[1, c] * reg[1, c], min(offn[c], ref_rows))
                    s = sr - reg[0, c] - eps * (ms - reg[1, c])
                    if abs(s) > spike_k:
                        outlier = True
                        stats[c, 1] += 1
                        ring[c, ringpos[c]] = row
                        ringpos[c] = (ringpos[c] + 1) % spike_count
                        oldest = ring[c, ringpos[c]]
                        if oldest >= 0 and row - oldest < spike_rows:
                            alarm |= 4
                    else:
                        if offn[c] >= arm_rows:
                            x = s * inv_sqrt_kappa[c]
                            cp[c] = max(0.0, cp[c] + x - nu)
                            cn[c] = max(0.0, cn[c] - x - nu)
                            if not excl[c]:
                                stats[c, 8] += 1  # an in-control row of the step test
                        if not excl[c] and cp[c] < 0.25 * h and cn[c] < 0.25 * h and ml == ml:
                            # the channel's offset and scale against the consensus: running
                            # means, then exponential ones over ref_rows (frozen while excluded
                            # or while a CUSUM sum is up: a step is not learnt as offset)
                            offn[c] += 1
                            w = inv_ref if offn[c] >= ref_rows else 1.0 / offn[c]
                            reg[0, c] += w * (sr - reg[0, c])
                            reg[1, c] += w * (ml - reg[1, c])
                            reg[2, c] += w * (ms * ml - reg[2, c])
                            reg[3, c] += w * (sr * ml - reg[3, c])
                            reg[4, c] += w * (ml * ml - reg[4, c])
                        ws[c] += s
                        ws2[c] += s * s
                        wn[c] += 1
                if cp[c] > h or cn[c] > h:
                    alarm |= 8
                if window_end:
                    if wn[c] >= noise_rows // 2 and wn[c] >= 2:
                        v = (ws2[c] - ws[c] * ws[c] / wn[c]) / (wn[c] - 1)
                        noise_flag[c] = 0
                        if v > noise_hi[c]:
                            noise_flag[c] = 16
                        elif v < noise_lo[c]:
                            noise_flag[c] = 2
                        if not excl[c]:
                            stats[c, 2] += 1
                    ws[c] = 0.0
                    ws2[c] = 0.0
                    wn[c] = 0
                alarm |= noise_flag[c]
                # decisions, with hysteresis on the way back
                if not excl[c]:
                    stats[c, 0] += 1
                    if alarm != 0:
                        changes += 1
                        excl[c] = True
                        reason[c] = alarm
                        healthy[c] = 0
                        if alarm & 1:
                            stats[c, 3] += 1
                        if alarm & 2:
                            stats[c, 4] += 1
                        if alarm & 4:
                            stats[c, 5] += 1
                        if alarm & 8:
                            stats[c, 6] += 1
                        if alarm & 16:
                            stats[c, 7] += 1
                else:
                    reason[c] |= alarm
                    if cp[c] > h:
                        cp[c] = h
                    if cn[c] > h:
                        cn[c] = h
                    if alarm != 0 or outlier or not ok or cp[c] > 0.5 * h or cn[c] > 0.5 * h:
                        healthy[c] = 0
                    else:
                        healthy[c] += 1
                    if healthy[c] >= readmit_rows:
                        changes += 1
                        excl[c] = False
                        reason[c] = 0
                        cp[c] = 0.0
                        cn[c] = 0.0
                        for r in range(spike_count):
                            ring[c, r] = -1
                out = 0
                if excl[c]:
                    out = 128 | reason[c]
                if outlier:
                    out |= 32
                mask[k, c] = out
    return changes


@njit(cache=True)
def subblock_sums(y, valid, offset, row0, rows, acc_n, acc, out_n, out):
    """One pass of sub-block statistics (docs/fdi.md §7): per channel, over sub-blocks of ``rows``
    rows aligned on the absolute row index (row ``row0`` is the block's first), the count of valid
    samples and the sum, sum of squares, minimum and maximum of yᵢ − offsetᵢ over them (the offset
    keeps the squares' precision). Read column by column, as the averager's prepared rows are
    laid out (Fortran order); a column of a sub-block whose samples are all valid takes a loop
    without selects. The sub-block still open at the block's end is carried in ``acc_n`` (int64[c])
    and ``acc`` (float64[4, c]: sum, squares, min, max; an empty one holds 0, 0, +inf, −inf), so
    blocks of any size give the same bits as one long block. Completed sub-blocks go to
    ``out_n`` (int64[b, c]) and ``out`` (float64[4, b, c]) in order; returns their number."""
    n, c = y.shape
    first = rows - row0 % rows  # rows up to the first boundary
    done = 0
    for j in range(c):
        o = offset[j]
        a = 0
        e = min(first, n)
        b = 0
        while a < n:
            k_n = acc_n[j]
            t1 = acc[0, j]
            t2 = acc[1, j]
            lo = acc[2, j]
            hi = acc[3, j]
            every = True
            for k in range(a, e):
                every &= valid[k, j]
            if every:
                for k in range(a, e):
                    d = y[k, j] - o
                    t1 += d
                    t2 += d * d
                    lo = min(lo, d)
                    hi = max(hi, d)
                k_n += e - a
            else:
                for k in range(a, e):
                    v = valid[k, j]
                    d = y[k, j] - o
                    d0 = d if v else 0.0
                    k_n += v
                    t1 += d0
                    t2 += d0 * d0
                    lo = min(lo, d if v else np.inf)
                    hi = max(hi, d if v else -np.inf)
            if (row0 + e) % rows == 0:
                out_n[b, j] = k_n
                out[0, b, j] = t1
                out[1, b, j] = t2
                out[2, b, j] = lo
                out[3, b, j] = hi
                b += 1
                k_n, t1, t2, lo, hi = 0, 0.0, 0.0, np.inf, -np.inf
            acc_n[j] = k_n
            acc[0, j] = t1
            acc[1, j] = t2
            acc[2, j] = lo
            acc[3, j] = hi
            a = e
            e = min(a + rows, n)
        done = b
    return done


_FLIP = np.int64(0x7FFFFFFFFFFFFFFF)


@intrinsic
def _bits(typingctx, x):
    """The bits of a float64 as an int64 (a bit cast, no conversion)."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))
    return types.int64(types.float64), codegen


@intrinsic
def _from_bits(typingctx, b):
    """The float64 of the bits b (int64): the inverse of :func:`_bits`."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.DoubleType())
    return types.float64(types.int64), codegen


@njit(cache=True, inline="always")
def _order_key(b):
    """The bits b of a float64 (as int64) turned into an int64 of the same order for all non-NaN
    values (−0 just below +0); its own inverse."""
    return b ^ ((b >> 63) & _FLIP)


@njit(cache=True)
def _subblock_pass(y, valid8, status, keep, stale_bit, a, e, offset, slope, grp, last, bad, t1, lo, hi, nrep):
    """Over rows [a, e) of every column j: the samples not valid (``valid8``: uint8) or whose status
    (column ``keep[j]`` of ``status``) has ``stale_bit``, and as if all were valid the sum of yᵢ − oᵢ,
    the extremes of yᵢ − oᵢ less the axis' trend slope·(k − centre), and how many values repeat
    their predecessor (``last[j]`` before row a); into ``bad``, ``t1``, ``lo``, ``hi``, ``nrep``.
    Each column's rows are read through a 1-D view (a contiguous slice of the Fortran-ordered
    block). The sums run down eight columns at once, each column's
    sum taken row after row (no reassociation: the bits depend on the sub-block's rows only, not
    on how the compiler vectorised a loop, which changed with whether the kernel was loaded from
    numba's cache); eight independent chains of additions keep the core busy where one chain
    waits on each addition. The extremes are exact whatever the order: each deviation is taken
    on its own (no sum) and its bits turned into an integer of the same order
    (:func:`_order_key`), whose minimum and maximum vectorise without fastmath (a floating-point
    compare-and-select keeps the loop scalar); the valid samples and the repeats are counted in
    the same loop. The status bytes are read per column only when some byte of the sub-block's
    rows (contiguous in the C-ordered status) has ``stale_bit``. The caller discards the sums
    and extremes of a column with an invalid sample (NaN or inf may be among them) and recounts
    any repeats row by row (a NaN ``last`` may be counted as one)."""
    c = y.shape[1]
    m = e - a
    cen = 0.5 * (m - 1)
    stale = 0
    for k in range(a, e):
        row = status[k]
        for q in range(row.shape[0]):
            stale |= row[q]
    stale &= stale_bit
    j = 0
    while j < c:
        w = min(8, c - j)  # the last group may be narrower: its missing columns repeat its last one
        j1, j2, j3 = j + min(1, w - 1), j + min(2, w - 1), j + min(3, w - 1)
        j4, j5, j6, j7 = j + min(4, w - 1), j + min(5, w - 1), j + min(6, w - 1), j + min(7, w - 1)
        c0, c1, c2, c3 = y[a:e, j], y[a:e, j1], y[a:e, j2], y[a:e, j3]
        c4, c5, c6, c7 = y[a:e, j4], y[a:e, j5], y[a:e, j6], y[a:e, j7]
        o0, o1, o2, o3 = offset[j], offset[j1], offset[j2], offset[j3]
        o4, o5, o6, o7 = offset[j4], offset[j5], offset[j6], offset[j7]
        s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
        for i in range(m):
            s0 += c0[i] - o0
            s1 += c1[i] - o1
            s2 += c2[i] - o2
            s3 += c3[i] - o3
            s4 += c4[i] - o4
            s5 += c5[i] - o5
            s6 += c6[i] - o6
            s7 += c7[i] - o7
        t1[j7], t1[j6], t1[j5], t1[j4] = s7, s6, s5, s4
        t1[j3], t1[j2], t1[j1], t1[j] = s3, s2, s1, s0
        j += w
    for j in range(c):
        col = y[a:e, j]
        vc = valid8[a:e, j]
        o = offset[j]
        sl = slope[grp[j]]
        sl = sl if sl == sl else 0.0
        # one loop down the column: the extremes' keys, the valid samples, the repeats
        kl = _order_key(_bits((col[0] - o) - sl * (0 - cen)))
        kh = kl
        ok = np.int64(vc[0])
        r = 1 if col[0] == last[j] else 0
        for i in range(1, m):
            kk = _order_key(_bits((col[i] - o) - sl * (i - cen)))
            kl = min(kl, kk)
            kh = max(kh, kk)
            ok += vc[i]
            r += col[i] == col[i - 1]
        b = m - ok
        if stale != 0:
            kj = keep[j]
            for k in range(a, e):
                b += (status[k, kj] & stale_bit) != 0
        bad[j] = b
        nrep[j] = r
        lo[j] = _from_bits(_order_key(kl))
        hi[j] = _from_bits(_order_key(kh))


@njit(cache=True, inline="always")
def _decide(c, alarm, outlier, ok, excl, reason, healthy, cp, cn, h, readmit_rows, rows, ring, spike_count, stats):
    """One decision step of channel c over ``rows`` rows (1 on the per-row path, a sub-block's
    rows otherwise): exclusion at an alarm, re-admission after ``readmit_rows`` healthy rows
    (hysteresis: no alarm, no outlier, no invalid sample, both CUSUM sums below h/2). Returns
    1 when the channel's state changed."""
    if not excl[c]:
        stats[c, 0] += rows
        if alarm != 0:
            excl[c] = True
            reason[c] = alarm
            healthy[c] = 0
            for b in range(5):
                if alarm & (1 << b):
                    stats[c, 3 + b] += 1
            return 1
        return 0
    reason[c] |= alarm
    if cp[c] > h:
        cp[c] = h
    if cn[c] > h:
        cn[c] = h
    if alarm != 0 or outlier or not ok or cp[c] > 0.5 * h or cn[c] > 0.5 * h:
        healthy[c] = 0
    else:
        healthy[c] += rows
    if healthy[c] >= readmit_rows:
        excl[c] = False
        reason[c] = 0
        cp[c] = 0.0
        cn[c] = 0.0
        for r in range(spike_count):
            ring[c, r] = -1
        return 1
    return 0


@njit(cache=True)
def fdi_run_subblocks(y, valid, valid8, status, keep, stale_bit, gidx, gstart, inv_sigma, inv_sqrt_kappa,
                      inv_sqrt_kappa_sub, stuck_run, noise_hi, noise_lo,
                      nu, h, spike_k, margin, spike_count, spike_rows, noise_blocks, dead_rows, readmit_rows,
                      ref_rows, arm_rows, sub, offset, row0, excl, reason, healthy, cp, cn, reg, offn, mlag, gprev,
                      rep, last, dead, ring, ringpos, ws, ws2, wn, noise_flag, stats, mask):
    """The monitor on sub-block statistics (docs/fdi.md §3, §7): rows [0, n) of a block whose first
    row ``row0`` starts a sub-block of ``sub`` rows (the last one may be shorter only at the end of
    the stream). ``valid`` (bool, ``valid8`` the same memory as uint8) is cleared where the mask is
    set, so it is what the fusion uses; STALE is read from the block's ``status`` (columns ``keep``). Per sub-block, one pass per channel over its column (Fortran order) gives the
    count, sum and extremes of yᵢ − offsetᵢ and runs the dead and stuck counters row by row; per
    axis, the consensus is the leave-one-out median of the channels' sub-block means. A sub-block
    in which an admitted channel's extreme residual lies within ``margin`` + the consensus'
    movement of ``spike_k``, or its stuck or dead counter fires, runs the per-row tests of
    :func:`fdi_run` for that axis (per-sample outliers, spikes, the exact row of a stuck or dead
    exclusion); the others never compute a per-row median. The CUSUM (in row units: Σ(xₖ − ν),
    threshold ``h``) and the variance test (the variance of √n·x̄ over ``noise_blocks`` sub-blocks)
    run on sub-block means in both cases. Returns the number of exclusions and re-admissions."""
    n, c = y.shape
    ng = gstart.shape[0] - 1
    scratch = np.empty(c)
    cons = np.empty(c)
    mean = np.empty(c)
    cnt = np.zeros(c, np.int64)
    lo = np.empty(c)
    hi = np.empty(c)
    hit = np.zeros(c, np.int64)
    rep0 = np.empty(c, np.int64)
    last0 = np.empty(c)
    dead0 = np.empty(c, np.int64)
    sbar = np.zeros(c)
    mbar = np.zeros(c)
    nsb = np.zeros(c, np.int64)
    outl = np.zeros(c, np.bool_)
    inv_ref = 1.0 / ref_rows
    keep_ref = 1.0 - inv_ref
    w_sub = 1.0 - keep_ref ** sub  # the weight of a whole sub-block in the exponential means
    sqrt_sub = np.sqrt(sub)
    epsj = np.zeros(c)
    dm = np.zeros(c)
    lastout = np.full(c, -1, np.int64)
    grp = np.empty(c, np.int64)
    slope = np.empty(ng)
    for g in range(ng):
        for q in range(gstart[g], gstart[g + 1]):
            grp[gidx[q]] = g
    pbad = np.empty(c, np.int64)  # the one pass' statistics of a sub-block, per channel
    psum = np.empty(c)
    plo = np.empty(c)
    phi = np.empty(c)
    prep = np.empty(c, np.int64)
    changes = 0
    a = 0
    while a < n:
        e = min(a + sub, n)
        rows = e - a
        sb = (row0 + a) // sub
        window_end = (sb + 1) % noise_blocks == 0
        # pass 1: per channel, down its column. The extremes are taken of yᵢ less the axis' rate
        # extrapolated linearly from the last two sub-blocks' consensus, so the common signal's
        # movement inside the sub-block (up to 1 σ in 64 rows at the seed's 10 Hz, 0.1 rad/s) does not
        # widen them
        cen = 0.5 * (a + e - 1)
        for g in range(ng):
            slope[g] = (gprev[0, g] - gprev[1, g]) / sub  # NaN without two sub-blocks of consensus
        _subblock_pass(y, valid8, status, keep, stale_bit, a, e, offset, slope, grp, last, pbad, psum, plo, phi,
                       prep)
        for j in range(c):
            sl = slope[grp[j]]
            sl = sl if sl == sl else 0.0
            rep0[j] = rep[j]
            last0[j] = last[j]
            dead0[j] = dead[j]
            o = offset[j]
            k_n = 0
            tk = 0.0
            fire = 0
            r_ = rep[j]
            l_ = last[j]
            d_ = dead[j]
            L = stuck_run[j]
            bad, t1, mn, mx, nrep = pbad[j], psum[j], plo[j], phi[j], prep[j]
            if bad == 0:  # every sample valid, none STALE: the common case
                k_n = e - a
                d_ = 0
                if nrep == 0:  # no value repeats its predecessor: the run ends at the first row
                    r_ = 0
                else:  # the runs, row by row (rare on a healthy channel)
                    for k in range(a, e):
                        r_ = r_ + 1 if y[k, j] == l_ else 0
                        l_ = y[k, j]
                        if r_ + 1 >= L:
                            fire |= 2
                l_ = y[e - 1, j]
            else:
                t1 = 0.0
                mn = np.inf
                mx = -np.inf
                for k in range(a, e):
                    v = y[k, j]
                    if valid[k, j] != 0:
                        d_ = 0
                        if v == l_ or (status[k, keep[j]] & stale_bit) != 0:
                            r_ += 1
                        else:
                            r_ = 0
                        l_ = v
                        dv = v - o
                        t1 += dv
                        tk += k - cen
                        dd = dv - sl * (k - cen)
                        mn = min(mn, dd)
                        mx = max(mx, dd)
                        k_n += 1
                    else:
                        d_ += 1
                        if d_ >= dead_rows:
                            fire |= 1
                    if r_ + 1 >= L:
                        fire |= 2
            rep[j] = r_
            last[j] = l_
            dead[j] = d_
            cnt[j] = k_n
            mean[j] = o + t1 / k_n if k_n > 0 else np.nan
            dmean = (t1 - sl * tk) / k_n if k_n > 0 else 0.0
            dm[j] = dmean
            lo[j] = mn - dmean
            hi[j] = mx - dmean
            hit[j] = fire
        for g in range(ng):
            g0, g1 = gstart[g], gstart[g + 1]
            # the consensus of the sub-block means (leave-one-out median of the valid channels in use)
            m = 0
            for q in range(g0, g1):
                j = gidx[q]
                if cnt[j] > 0 and not excl[j]:
                    scratch[m] = mean[j]
                    m += 1
            every = m < 3
            if every:
                m = 0
                for q in range(g0, g1):
                    j = gidx[q]
                    if cnt[j] > 0:
                        scratch[m] = mean[j]
                        m += 1
            have = m >= 3
            if have:
                below, mid, above = _middle(scratch, m)
                gprev[1, g] = gprev[0, g]
                gprev[0, g] = mid if m % 2 == 1 else 0.5 * (below + mid)
            else:
                gprev[0, g] = np.nan
                gprev[1, g] = np.nan
            flagged = False
            for q in range(g0, g1):
                j = gidx[q]
                outl[j] = False
                nsb[j] = 0
                if have and cnt[j] > 0:
                    member = every or not excl[j]
                    cons[j] = _leave_one_out(mean[j], member, m, below, mid, above)
                    sr = (mean[j] - cons[j]) * inv_sigma[j]
                    ms = cons[j] * inv_sigma[j]
                    eps = scale_difference(reg[3, j] - reg[0, j] * reg[1, j], reg[2, j] - reg[1, j] * reg[1, j],
                                           reg[4, j] - reg[1, j] * reg[1, j], min(offn[j], ref_rows))
                    s = sr - reg[0, j] - eps * (ms - reg[1, j])
                    epsj[j] = eps
                    sbar[j] = s
                    mbar[j] = ms
                    nsb[j] = cnt[j]
                    # a per-row residual differs from s + (y − trend − mean)/σ by the rate's
                    # curvature against the extrapolated trend and the row median's own noise: the
                    # margin; without a trend (the first sub-blocks, after a gap) the rows are tested
                    ext = max(hi[j] * inv_sigma[j] + s, -lo[j] * inv_sigma[j] - s)
                    outl[j] = ext > spike_k - margin or not slope[g] == slope[g]
                else:
                    cons[j] = np.nan
                if not excl[j] and (hit[j] != 0 or outl[j]):
                    flagged = True
            if flagged:
                # the per-row tests of fdi_run on this sub-block's rows, for this axis
                for q in range(g0, g1):
                    j = gidx[q]
                    rep[j] = rep0[j]
                    last[j] = last0[j]
                    dead[j] = dead0[j]
                    sbar[j] = 0.0
                    mbar[j] = 0.0
                    nsb[j] = 0
                    outl[j] = False
                for k in range(a, e):
                    row = row0 + k
                    hv = row_consensus(y, k, valid, excl, gidx, g0, g1, scratch, cons)
                    for q in range(g0, g1):
                        j = gidx[q]
                        alarm = 0
                        outlier = False
                        ok = valid[k, j] != 0
                        if ok:
                            dead[j] = 0
                        else:
                            dead[j] += 1
                            if dead[j] >= dead_rows:
                                alarm |= 1
                        if ok and (y[k, j] == last[j] or (status[k, keep[j]] & stale_bit) != 0):
                            rep[j] += 1
                        elif ok:
                            rep[j] = 0
                        if ok:
                            last[j] = y[k, j]
                        if rep[j] + 1 >= stuck_run[j]:
                            alarm |= 2
                        if ok and hv:
                            sr = (y[k, j] - cons[j]) * inv_sigma[j]
                            ms = cons[j] * inv_sigma[j]
                            eps = scale_difference(reg[3, j] - reg[0, j] * reg[1, j],
                                                   reg[2, j] - reg[1, j] * reg[1, j],
                                                   reg[4, j] - reg[1, j] * reg[1, j], min(offn[j], ref_rows))
                            epsj[j] = eps
                            s = sr - reg[0, j] - eps * (ms - reg[1, j])
                            if abs(s) > spike_k:
                                outlier = True
                                outl[j] = True
                                stats[j, 1] += 1
                                ring[j, ringpos[j]] = row
                                ringpos[j] = (ringpos[j] + 1) % spike_count
                                oldest = ring[j, ringpos[j]]
                                if oldest >= 0 and row - oldest < spike_rows:
                                    alarm |= 4
                            else:
                                sbar[j] += s
                                mbar[j] += ms
                                nsb[j] += 1
                        if k < e - 1:  # (the last row's decision waits for the sub-block tests below)
                            changes += _decide(j, alarm, outlier, ok, excl, reason, healthy, cp, cn, h,
                                               readmit_rows, 1, ring, spike_count, stats)
                            out = (128 | reason[j]) if excl[j] else 0
                            if outlier:
                                out |= 32
                            mask[k, j] = out
                            if out != 0:
                                valid[k, j] = False
                        if k == e - 1:
                            hit[j] = alarm
                            outl[j] = outlier
                            cnt[j] = ok
                for q in range(g0, g1):
                    j = gidx[q]
                    if nsb[j] > 0:
                        sbar[j] /= nsb[j]
                        mbar[j] /= nsb[j]
            # the sub-block tests (CUSUM, variance, offset learning) and the decision in its last row
            for q in range(g0, g1):
                j = gidx[q]
                alarm = hit[j]
                lastout[j] = -1
                if not flagged and excl[j] and outl[j] and nsb[j] > 0:
                    # an excluded channel's extremes near spike_k: its rows against the consensus'
                    # trend find its outliers, which leave the sub-block's mean (as on the per-row
                    # path), and the last of them, after which its healthy time runs
                    sl = slope[g] if slope[g] == slope[g] else 0.0
                    ssum = 0.0
                    ns = 0
                    for k in range(a, e):
                        if valid[k, j]:
                            dk = (y[k, j] - offset[j] - sl * (k - cen) - dm[j]) * inv_sigma[j] + sbar[j]
                            if abs(dk) > spike_k:
                                lastout[j] = k
                            else:
                                ssum += dk
                                ns += 1
                    outl[j] = lastout[j] >= 0
                    if ns > 0:
                        sbar[j] = ssum / ns
                    nsb[j] = ns
                nj = nsb[j]
                if nj > 0:
                    if offn[j] >= arm_rows:
                        x = sbar[j] * inv_sqrt_kappa[j]
                        cp[j] = max(0.0, cp[j] + nj * (x - nu))
                        cn[j] = max(0.0, cn[j] - nj * (x + nu))
                        if not excl[j]:
                            stats[j, 8] += nj
                    ml = mlag[j]
                    if not excl[j] and cp[j] < 0.25 * h and cn[j] < 0.25 * h and ml == ml:
                        # back to the raw residual: s + a + ε(m − b), ε as it was in this sub-block
                        sr = sbar[j] + reg[0, j] + epsj[j] * (mbar[j] - reg[1, j])
                        ms = mbar[j]
                        offn[j] += nj
                        if offn[j] < ref_rows:
                            w = nj / offn[j]
                        else:
                            w = w_sub if nj == sub else 1.0 - keep_ref ** nj
                        reg[0, j] += w * (sr - reg[0, j])
                        reg[1, j] += w * (ml - reg[1, j])
                        reg[2, j] += w * (ms * ml - reg[2, j])
                        reg[3, j] += w * (sr * ml - reg[3, j])
                        reg[4, j] += w * (ml * ml - reg[4, j])
                    z = sbar[j] * inv_sqrt_kappa_sub[j] * (sqrt_sub if nj == sub else np.sqrt(nj))
                    ws[j] += z
                    ws2[j] += z * z
                    wn[j] += 1
                    mlag[j] = mbar[j]
                else:
                    mlag[j] = np.nan
                if cp[j] > h or cn[j] > h:
                    alarm |= 8
                if window_end:
                    if wn[j] >= noise_blocks // 2 and wn[j] >= 2:
                        v = (ws2[j] - ws[j] * ws[j] / wn[j]) / (wn[j] - 1)
                        noise_flag[j] = 0
                        if v > noise_hi[j]:
                            noise_flag[j] = 16
                        elif v < noise_lo[j]:
                            noise_flag[j] = 2
                        if not excl[j]:
                            stats[j, 2] += 1
                    ws[j] = 0.0
                    ws2[j] = 0.0
                    wn[j] = 0
                alarm |= noise_flag[j]
                if flagged:
                    changes += _decide(j, alarm, outl[j], cnt[j] > 0, excl, reason, healthy, cp, cn, h,
                                       readmit_rows, 1, ring, spike_count, stats)
                    out = ((128 | reason[j]) if excl[j] else 0) | (32 if outl[j] else 0)
                    mask[e - 1, j] = out
                    if out != 0:
                        valid[e - 1, j] = False
                if lastout[j] >= 0:
                    changes += _decide(j, alarm, True, cnt[j] == rows, excl, reason, healthy, cp, cn, h,
                                       readmit_rows, rows, ring, spike_count, stats)
                    if healthy[j] == 0 and excl[j] and alarm == 0:
                        healthy[j] = e - 1 - lastout[j]
                    was = (128 | reason[j]) if excl[j] else 0
                    for k in range(a, e):
                        mask[k, j] = was
                        valid[k, j] = False
                    continue
                if flagged:
                    continue
                if excl[j] and alarm == 0 and not outl[j] and cnt[j] == rows and min(cp[j], h) <= 0.5 * h \
                        and min(cn[j], h) <= 0.5 * h and healthy[j] + rows >= readmit_rows:
                    # re-admitted inside this sub-block, in the row its healthy time is complete
                    kr = a + max(readmit_rows - healthy[j], 1) - 1
                    was = 128 | reason[j]
                    for k in range(a, kr):
                        mask[k, j] = was
                        valid[k, j] = False
                    cp[j] = 0.0
                    cn[j] = 0.0
                    excl[j] = False
                    reason[j] = 0
                    healthy[j] += rows
                    for r in range(spike_count):
                        ring[j, r] = -1
                    stats[j, 0] += e - kr
                    changes += 1
                elif not excl[j] and alarm == 0:  # the common case: _decide counts the rows, no more
                    stats[j, 0] += rows
                    mask[e - 1, j] = 0
                else:
                    was = (128 | reason[j]) if excl[j] else 0
                    changes += _decide(j, alarm, outl[j], cnt[j] == rows, excl, reason, healthy, cp, cn, h,
                                       readmit_rows, rows, ring, spike_count, stats)
                    if was != 0:  # the decision takes effect in the sub-block's last row
                        for k in range(a, e - 1):
                            mask[k, j] = was
                            valid[k, j] = False
                    out = (128 | reason[j]) if excl[j] else 0
                    mask[e - 1, j] = out
                    if out != 0:
                        valid[e - 1, j] = False
        a = e
    return changes
