// Exact uniform-grid nearest neighbours and batched point-to-plane ICP (Open3D's legacy algorithm).
//
// Built at first use by neucov/icp/_native/build.py and called through ctypes; plain C ABI, no
// Python or torch headers. Compiled without FMA contraction so sums round like Open3D's generic build.
//
// Grid: cells of side `cell` over the map bounding box padded by r + cell. Cell c (centre x_c) lists
// every map point p with |p - x_c| <= rho_c, rho_c = min(d1_c + 2h + extra, r + h + extra), where
// d1_c is the centre's nearest map distance and h the half diagonal; entries are sorted by
// |p - x_c|. For a query q in the cell, its nearest point p* (if |p* - q| < r) has
// |p* - x_c| <= |p* - q| + |q - x_c| <= min(d1_c + h, r) + h, so it is listed; a listed point at
// |p - x_c| = s is at least s - |q - x_c| away, which lets the scan stop early; a point that is not
// listed is farther than rho_c - |q - x_c|. Distances are stored rounded down, so bounds stay valid.
//
// Reuse: after a search at q with nearest p1 (distance d1), the nearest is unchanged at any q' closer
// to q than every bisector plane between p1 and another map point p_j: the plane is
// (d_j^2 - d1^2) / (2 |p_j - p1|) from q, computed for the points the search examined, and at least
// (L - d1) / 2 for the others (L: a lower bound on their distance, since |p_j - p1| <= d_j + d1).
// With no neighbour inside r and a lower bound L on the nearest distance, there is none at any q'
// with |q' - q| < L - r. A thread's buffers stay valid from one trial to the next, so a trial's
// first pass reuses what the thread's previous trials searched. A second set, the buffers as the
// previous trial left them (its last searches, made where it converged), is tried when a point's
// own bound fails: most trials end in the same minimum, so a trial that arrives there finds its
// neighbours certified instead of searching again (deployment regime: half the searches). Reuse
// changes nothing in the result, only the work.
//
// Quick searches: a point that moved more than kQuickMove since its last search (the early
// passes of a trial that starts metres away) will most likely move past any bound again, so its
// search stops as soon as the nearest point is certain instead of the second nearest, and skips
// the bisector planes; its bound is then half the gap to the nearest of the other points,
// examined or not. The nearest point, and so the result, is the same either way.
//
// Coarse phase (coarse_stride k >= 2; off at 0, and then every trial is Open3D's loop exactly):
// a trial first iterates on every k-th point of the (spatially ordered) scan until an update
// moves it less than kCoarseExitM and kCoarseExitRad, then runs Open3D's loop from there, which
// ends at the same minimum in a few passes. A trial whose coarse phase does not settle within
// max_it updates, or whose loop then reaches max_it, is one that Open3D stops at its iteration
// cap while still moving; it is run again as Open3D's loop from its start, so that it ends where
// Open3D's does. Not bit-identical to Open3D's loop: the tolerance is the benchmark's.

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <limits>
#include <numeric>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kSlackEps = 1e-9;  // metres kept off every reuse bound against rounding
constexpr double kQuickMove = 0.1;  // metres moved since the last search that make the next quick
constexpr double kCoarseExitM = 0.005;     // a coarse update smaller than this (m) ...
constexpr double kCoarseExitRad = 0.0002;  // ... and this (rad) ends the coarse phase

float round_down(double v) {
    float f = static_cast<float>(v);
    if (static_cast<double>(f) > v) f = std::nextafter(f, -std::numeric_limits<float>::infinity());
    return f;
}

// Cells are stored in 8 x 8 x 8 blocks (dims are multiples of 8) so that neighbouring cells share
// cache lines and pages; the same index is computed by nn_grid.cell_index.
inline int64_t cell_index(int i, int j, int k, const int32_t* dims) {
    const int64_t nby = dims[1] >> 3, nbz = dims[2] >> 3;
    const int64_t block = ((int64_t)(i >> 3) * nby + (j >> 3)) * nbz + (k >> 3);
    return (block << 9) | ((i & 7) << 6) | ((j & 7) << 3) | (k & 7);
}

struct GridBuild {
    double origin[3];
    int32_t dims[3];
    std::vector<int32_t> blocks;  // (nblocks,) slot of each 8 x 8 x 8 block, -1: lists nothing
    // start, cand, dc, rho over the stored blocks' cells (slot * 512 + index in the block)
    std::vector<int32_t> start;
    std::vector<int32_t> cand;
    std::vector<float> dc;
    std::vector<float> rho;
    float rho_empty = 0.0f;  // rho of every cell of a block that is not stored
};

}  // namespace

extern "C" {

// The grid arrays as the ICP kernel reads them (all owned by the caller).
struct NcgGrid {
    double origin[3];
    double cell;
    int32_t dims[3];
    const int32_t* start;  // (ncells + 1,)
    const void* entries;   // (ncand,) {int32 map index, float32 |p - centre| rounded down}
    const float* rho;      // (ncells,) non-listed points are farther than this from the centre
    const double* records; // (M, 8) x, y, z, nx, ny, nz, 0, 0: one 64-byte line per map point
    double lo[3];          // map bounding box
    double hi[3];
};

// Builds the lists in one pass over the map: every (cell, point) pair whose centre distance is
// within r + h + extra is recorded once, then bucketed. The work is done over the 8 x 8 x 8
// blocks that hold such a pair only (11% of a simulated street map's padded box, 1,277 of
// 11,151 blocks), so it follows the map's surface, not its bounding box; the export writes the
// dense arrays the kernel reads.
void* ncg_grid_build(const double* map, int64_t M, double cell, double r, double extra,
                     int32_t* dims_out, double* origin_out, int64_t* ncand_out) {
    auto* g = new GridBuild();
    double lo[3] = {kInf, kInf, kInf}, hi[3] = {-kInf, -kInf, -kInf};
    for (int64_t j = 0; j < M; ++j)
        for (int a = 0; a < 3; ++a) {
            lo[a] = std::min(lo[a], map[3 * j + a]);
            hi[a] = std::max(hi[a], map[3 * j + a]);
        }
    const double pad = r + cell;
    for (int a = 0; a < 3; ++a) {
        g->origin[a] = lo[a] - pad;
        const int d = static_cast<int>(std::ceil((hi[a] - lo[a] + 2 * pad) / cell)) + 1;
        g->dims[a] = (d + 7) / 8 * 8;
    }
    const int64_t nblocks =
        static_cast<int64_t>(g->dims[0] >> 3) * (g->dims[1] >> 3) * (g->dims[2] >> 3);
    const double h = 0.5 * cell * std::sqrt(3.0);
    const double r_max = r + h + extra;

    // Every cell whose centre is within r_max of a map point, with that distance.
    struct Touch {
        int64_t cell;  // dense index, then stored index
        double d;
        int32_t j;
    };
    std::vector<Touch> touch;
    const double per_point = 4.19 * std::pow(r_max / cell + 1.0, 3);
    touch.reserve(static_cast<size_t>(std::min<double>(per_point * M, 1e9)));
    for (int64_t j = 0; j < M; ++j) {
        const double* p = map + 3 * j;
        int lo_i[3], hi_i[3];
        for (int a = 0; a < 3; ++a) {
            lo_i[a] = std::max(0, (int)std::ceil((p[a] - r_max - g->origin[a]) / cell - 0.5));
            hi_i[a] = std::min(g->dims[a] - 1,
                               (int)std::floor((p[a] + r_max - g->origin[a]) / cell - 0.5));
        }
        for (int ix = lo_i[0]; ix <= hi_i[0]; ++ix) {
            const double dx = g->origin[0] + (ix + 0.5) * cell - p[0];
            for (int iy = lo_i[1]; iy <= hi_i[1]; ++iy) {
                const double dy = g->origin[1] + (iy + 0.5) * cell - p[1];
                const double dxy = dx * dx + dy * dy;
                if (dxy > r_max * r_max) continue;
                for (int iz = lo_i[2]; iz <= hi_i[2]; ++iz) {
                    const double dz = g->origin[2] + (iz + 0.5) * cell - p[2];
                    const double d2 = dxy + dz * dz;
                    if (d2 > r_max * r_max) continue;
                    touch.push_back({cell_index(ix, iy, iz, g->dims), std::sqrt(d2),
                                     static_cast<int32_t>(j)});
                }
            }
        }
    }
    g->blocks.assign(nblocks, -1);
    for (const Touch& t : touch) g->blocks[t.cell >> 9] = 0;
    int64_t nstored = 0;
    for (int64_t b = 0; b < nblocks; ++b)
        if (g->blocks[b] == 0) g->blocks[b] = static_cast<int32_t>(nstored++);
    const int64_t ncells = nstored << 9;
    for (Touch& t : touch)
        t.cell = (static_cast<int64_t>(g->blocks[t.cell >> 9]) << 9) | (t.cell & 511);

    std::vector<double> limit(ncells, kInf);  // first d1 of each centre, then rho
    for (const Touch& t : touch) limit[t.cell] = std::min(limit[t.cell], t.d);
    g->rho.resize(ncells);
    for (int64_t c = 0; c < ncells; ++c) {
        limit[c] = std::min(limit[c] + 2 * h + extra, r_max);
        g->rho[c] = round_down(limit[c]);
    }
    std::vector<int64_t> count(ncells + 1, 0);
    for (const Touch& t : touch)
        if (t.d <= limit[t.cell]) ++count[t.cell + 1];
    for (int64_t c = 0; c < ncells; ++c) count[c + 1] += count[c];
    const int64_t ncand = count[ncells];
    if (ncand >= std::numeric_limits<int32_t>::max()) {
        delete g;
        *ncand_out = -1;
        return nullptr;
    }
    g->start.assign(count.begin(), count.end());
    g->cand.resize(ncand);
    std::vector<double> dist(ncand);
    std::vector<int64_t> pos(count.begin(), count.end() - 1);
    for (const Touch& t : touch)
        if (t.d <= limit[t.cell]) {
            g->cand[pos[t.cell]] = t.j;
            dist[pos[t.cell]] = t.d;
            ++pos[t.cell];
        }
    std::vector<Touch>().swap(touch);
    g->dc.resize(ncand);
#pragma omp parallel
    {
        std::vector<std::pair<double, int32_t>> tmp;
#pragma omp for schedule(dynamic, 4096)
        for (int64_t c = 0; c < ncells; ++c) {
            const int64_t s = count[c], e = count[c + 1];
            tmp.clear();
            for (int64_t k = s; k < e; ++k) tmp.emplace_back(dist[k], g->cand[k]);
            std::sort(tmp.begin(), tmp.end());
            for (int64_t k = s; k < e; ++k) {
                g->dc[k] = round_down(tmp[k - s].first);
                g->cand[k] = tmp[k - s].second;
            }
        }
    }
    g->rho_empty = round_down(r_max);
    for (int a = 0; a < 3; ++a) {
        dims_out[a] = g->dims[a];
        origin_out[a] = g->origin[a];
    }
    *ncand_out = ncand;
    return g;
}

// The dense arrays the kernel reads (ncells + 1 and ncells long): a stored block's cells are
// copied, every cell of another block lists nothing and gets rho_empty.
void ncg_grid_export(void* handle, int32_t* start, int32_t* cand, float* dc, float* rho) {
    auto* g = static_cast<GridBuild*>(handle);
    const int64_t nblocks = static_cast<int64_t>(g->blocks.size());
    int32_t at = 0;  // entries listed by the blocks before this one
    for (int64_t b = 0; b < nblocks; ++b) {
        const int32_t slot = g->blocks[b];
        int32_t* st = start + (b << 9);
        float* rh = rho + (b << 9);
        if (slot < 0) {
            std::fill(st, st + 512, at);
            std::fill(rh, rh + 512, g->rho_empty);
        } else {
            const int64_t s = static_cast<int64_t>(slot) << 9;
            std::copy(g->start.begin() + s, g->start.begin() + s + 512, st);
            std::copy(g->rho.begin() + s, g->rho.begin() + s + 512, rh);
            at = g->start[s + 512];
        }
    }
    start[nblocks << 9] = at;
    std::copy(g->cand.begin(), g->cand.end(), cand);
    std::copy(g->dc.begin(), g->dc.end(), dc);
}

void ncg_grid_free(void* handle) { delete static_cast<GridBuild*>(handle); }

}  // extern "C"

namespace {

struct Entry {
    int32_t idx;
    float dc;
};

// Nearest map point of q within r, and how far q may move before the answer can change.
// Returns the index (or -1 when none is closer than r); *slack receives the reuse bound, the
// cheaper one when `quick`.
inline int32_t grid_search(const NcgGrid& g, const double* q, double r, bool quick,
                           double* slack) {
    int idx[3];
    const double inv = 1.0 / g.cell;
    for (int a = 0; a < 3; ++a) {
        const double f = std::floor((q[a] - g.origin[a]) * inv);
        if (!(f >= 0.0 && f < g.dims[a])) {
            // Outside the padded grid: the map's bounding box is farther than r.
            double L2 = 0.0;
            for (int b = 0; b < 3; ++b) {
                const double e = std::max({g.lo[b] - q[b], 0.0, q[b] - g.hi[b]});
                L2 += e * e;
            }
            *slack = std::sqrt(L2) - r - kSlackEps;
            return -1;
        }
        idx[a] = static_cast<int>(f);
    }
    const int64_t c = cell_index(idx[0], idx[1], idx[2], g.dims);
    const Entry* ent = static_cast<const Entry*>(g.entries);
    double cc[3];
    for (int a = 0; a < 3; ++a) cc[a] = g.origin[a] + (idx[a] + 0.5) * g.cell;
    const double dq = std::sqrt((q[0] - cc[0]) * (q[0] - cc[0]) + (q[1] - cc[1]) * (q[1] - cc[1]) +
                                (q[2] - cc[2]) * (q[2] - cc[2]));
    double b1 = kInf, b2 = kInf;  // squared distances of the two nearest listed points
    int32_t j1 = -1;
    double stop = kInf;  // lower bound on the distance of the listed points not examined
    const int32_t s = g.start[c], e = g.start[c + 1];
    for (int32_t k = s; k < e; ++k) {
        const double lb = static_cast<double>(ent[k].dc) - dq;
        if (lb > 0.0 && lb * lb > (quick ? b1 : b2)) {
            stop = lb;
            break;
        }
        const int32_t j = ent[k].idx;
        const double* p = g.records + 8 * j;
        const double dx = q[0] - p[0], dy = q[1] - p[1], dz = q[2] - p[2];
        const double d2 = dx * dx + dy * dy + dz * dz;
        if (d2 < b1) {
            b2 = b1;
            b1 = d2;
            j1 = j;
        } else if (d2 < b2) {
            b2 = d2;
        }
    }
    const double outside = static_cast<double>(g.rho[c]) - dq;
    const double d1 = std::sqrt(b1);
    if (j1 >= 0 && b1 < r * r) {
        // Points not examined (listed beyond `stop`, or not listed): half the distance gap.
        const double unexamined = std::min(stop, outside);
        if (quick) {  // every other point is at least min(unexamined, sqrt(b2)) away
            *slack = 0.5 * (std::min(unexamined, std::sqrt(b2)) - d1) - kSlackEps;
            return j1;
        }
        double sl = 0.5 * (unexamined - d1);
        // Points examined: the distance from q to their bisector plane with p1 (in cache now).
        const double* p1 = g.records + 8 * j1;
        for (int32_t k = s; k < e; ++k) {
            if (static_cast<double>(ent[k].dc) - dq >= unexamined) break;
            const int32_t j = ent[k].idx;
            if (j == j1) continue;
            const double* p = g.records + 8 * j;
            const double dx = q[0] - p[0], dy = q[1] - p[1], dz = q[2] - p[2];
            const double ex = p[0] - p1[0], ey = p[1] - p1[1], ez = p[2] - p1[2];
            const double sep = std::sqrt(ex * ex + ey * ey + ez * ez);
            const double dj2 = dx * dx + dy * dy + dz * dz;
            sl = std::min(sl, sep > 0.0 ? (dj2 - b1) / (2.0 * sep) : 0.0);
        }
        *slack = sl - kSlackEps;
        return j1;
    }
    *slack = std::min(d1, outside) - r - kSlackEps;
    return -1;
}

struct PassResult {
    double JTJ[21];  // upper triangle, row-major, Open3D order [omega; t]
    double JTr[6];
    int64_t count;
    double err2;
};

struct TrialBuffers {
    std::vector<double> anchor;  // (N, 3) where each point was last searched
    std::vector<double> slack;   // (N,) movement allowed before searching again
    std::vector<int32_t> nn;     // (N,)
};

void icp_pass(const NcgGrid& g, const double* S, int64_t N, const double* T, double r, bool reuse,
              bool first, TrialBuffers& buf, const TrialBuffers* basin, PassResult& out,
              int64_t& searches) {
    // Accumulators in locals, written to `out` once: through the struct the compiler must
    // assume they alias the map and scan arrays and reload/store them for every point.
    double A[21] = {0.0};
    double B[6] = {0.0};
    int64_t count = 0;
    double err2 = 0.0;
    const double r2 = r * r;
    constexpr int64_t kAhead = 12;  // points whose cell record (or kept neighbour) is prefetched
    const double inv = 1.0 / g.cell;
    for (int64_t i = 0; i < N; ++i) {
        // Two-stage software prefetch: the cell record kAhead points ahead, then that cell's list
        // (now cached record) kAhead / 2 points ahead; a kept neighbour's map record directly.
        for (int stage = 0; stage < 2; ++stage) {
            const int64_t m = i + (stage == 0 ? kAhead : kAhead / 2);
            if (m >= N) continue;
            if (reuse && !first && buf.slack[m] > 0.0) {
                if (stage == 0 && buf.nn[m] >= 0) __builtin_prefetch(g.records + 8 * buf.nn[m]);
                continue;
            }
            const double* s = S + 3 * m;
            int id[3];
            bool in = true;
            for (int a = 0; a < 3; ++a) {
                const double f = std::floor((T[4 * a] * s[0] + T[4 * a + 1] * s[1] +
                                             T[4 * a + 2] * s[2] + T[4 * a + 3] - g.origin[a]) *
                                            inv);
                in = in && f >= 0.0 && f < g.dims[a];
                id[a] = in ? static_cast<int>(f) : 0;
            }
            if (!in) continue;
            const int64_t c = cell_index(id[0], id[1], id[2], g.dims);
            if (stage == 0) {
                __builtin_prefetch(g.start + c);
                __builtin_prefetch(g.rho + c);
            } else {
                __builtin_prefetch(static_cast<const Entry*>(g.entries) + g.start[c]);
            }
        }
        const double* s = S + 3 * i;
        double q[3];
        for (int a = 0; a < 3; ++a)
            q[a] = T[4 * a] * s[0] + T[4 * a + 1] * s[1] + T[4 * a + 2] * s[2] + T[4 * a + 3];
        double* anc = &buf.anchor[3 * i];
        int32_t j;
        bool hit = false, quick = !reuse;  // without reuse no bound is needed
        if (reuse && !first) {
            const double dx = q[0] - anc[0], dy = q[1] - anc[1], dz = q[2] - anc[2];
            const double moved2 = dx * dx + dy * dy + dz * dz;
            hit = buf.slack[i] > 0.0 && moved2 < buf.slack[i] * buf.slack[i];
            quick = moved2 > kQuickMove * kQuickMove;
            if (!hit && basin != nullptr) {  // certified by the previous trial's last search
                const double* ban = &basin->anchor[3 * i];
                const double bx = q[0] - ban[0], by = q[1] - ban[1], bz = q[2] - ban[2];
                const double bs = basin->slack[i];
                if (bs > 0.0 && bx * bx + by * by + bz * bz < bs * bs) {
                    hit = true;
                    anc[0] = ban[0];
                    anc[1] = ban[1];
                    anc[2] = ban[2];
                    buf.slack[i] = bs;
                    buf.nn[i] = basin->nn[i];
                }
            }
        }
        if (hit) {
            j = buf.nn[i];
        } else {
            double sl;
            j = grid_search(g, q, r, quick, &sl);
            ++searches;
            anc[0] = q[0];
            anc[1] = q[1];
            anc[2] = q[2];
            buf.slack[i] = sl;
            buf.nn[i] = j;
        }
        if (j < 0) continue;
        const double* p = g.records + 8 * j;
        const double dx = q[0] - p[0], dy = q[1] - p[1], dz = q[2] - p[2];
        const double d2 = dx * dx + dy * dy + dz * dz;
        if (!(d2 < r2)) continue;
        const double* n = p + 3;
        const double res = dx * n[0] + dy * n[1] + dz * n[2];
        // Scalars, not an array: GCC's vectorised loads from a stack array stall on store
        // forwarding here and cost more than the arithmetic.
        const double j0 = q[1] * n[2] - q[2] * n[1], j1 = q[2] * n[0] - q[0] * n[2];
        const double j2 = q[0] * n[1] - q[1] * n[0], j3 = n[0], j4 = n[1], j5 = n[2];
        A[0] += j0 * j0, A[1] += j0 * j1, A[2] += j0 * j2, A[3] += j0 * j3, A[4] += j0 * j4;
        A[5] += j0 * j5, A[6] += j1 * j1, A[7] += j1 * j2, A[8] += j1 * j3, A[9] += j1 * j4;
        A[10] += j1 * j5, A[11] += j2 * j2, A[12] += j2 * j3, A[13] += j2 * j4;
        A[14] += j2 * j5, A[15] += j3 * j3, A[16] += j3 * j4, A[17] += j3 * j5;
        A[18] += j4 * j4, A[19] += j4 * j5, A[20] += j5 * j5;
        B[0] += j0 * res, B[1] += j1 * res, B[2] += j2 * res;
        B[3] += j3 * res, B[4] += j4 * res, B[5] += j5 * res;
        ++count;
        err2 += d2;
    }
    std::copy(A, A + 21, out.JTJ);
    std::copy(B, B + 6, out.JTr);
    out.count = count;
    out.err2 = err2;
}

// Eigen's LDLT with diagonal pivoting and its pseudo-inverse of D, x = A^-1 b.
void ldlt_solve(const double* A_in, const double* b_in, double* x) {
    constexpr int n = 6;
    double A[n][n];
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < n; ++j) A[i][j] = A_in[i * n + j];
    int transp[n];
    bool zero_all = false;
    for (int k = 0; k < n; ++k) {
        int big = k;
        for (int i = k + 1; i < n; ++i)
            if (std::abs(A[i][i]) > std::abs(A[big][big])) big = i;
        transp[k] = big;
        if (big != k) {
            for (int j = 0; j < n; ++j) std::swap(A[k][j], A[big][j]);
            for (int i = 0; i < n; ++i) std::swap(A[i][k], A[i][big]);
        }
        double temp[n];
        for (int j = 0; j < k; ++j) temp[j] = A[j][j] * A[k][j];
        for (int j = 0; j < k; ++j) A[k][k] -= A[k][j] * temp[j];
        for (int i = k + 1; i < n; ++i)
            for (int j = 0; j < k; ++j) A[i][k] -= A[i][j] * temp[j];
        const double akk = A[k][k];
        if (k == 0 && !(std::abs(akk) > 0.0)) {
            zero_all = true;
            break;
        }
        if (std::abs(akk) > 0.0)
            for (int i = k + 1; i < n; ++i) A[i][k] /= akk;
    }
    if (zero_all) {
        for (int i = 0; i < n; ++i) x[i] = 0.0;
        return;
    }
    double y[n];
    for (int i = 0; i < n; ++i) y[i] = b_in[i];
    for (int k = 0; k < n; ++k) std::swap(y[k], y[transp[k]]);
    for (int i = 0; i < n; ++i)
        for (int j = 0; j < i; ++j) y[i] -= A[i][j] * y[j];
    for (int i = 0; i < n; ++i) y[i] = std::abs(A[i][i]) > std::numeric_limits<double>::min()
                                           ? y[i] / A[i][i]
                                           : 0.0;
    for (int i = n - 1; i >= 0; --i)
        for (int j = i + 1; j < n; ++j) y[i] -= A[j][i] * y[j];
    for (int k = n - 1; k >= 0; --k) std::swap(y[k], y[transp[k]]);
    for (int i = 0; i < n; ++i) x[i] = y[i];
}

// Open3D's TransformVector6dToMatrix4d: Rz(x2) Ry(x1) Rx(x0) via Eigen's quaternion product.
void vec6_to_matrix(const double* x, double* U) {
    const double hx = 0.5 * x[0], hy = 0.5 * x[1], hz = 0.5 * x[2];
    const double qz[4] = {std::cos(hz), 0.0, 0.0, std::sin(hz)};  // w, x, y, z
    const double qy[4] = {std::cos(hy), 0.0, std::sin(hy), 0.0};
    const double qx[4] = {std::cos(hx), std::sin(hx), 0.0, 0.0};
    auto mul = [](const double* a, const double* b, double* o) {
        o[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
        o[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
        o[2] = a[0] * b[2] + a[2] * b[0] + a[3] * b[1] - a[1] * b[3];
        o[3] = a[0] * b[3] + a[3] * b[0] + a[1] * b[2] - a[2] * b[1];
    };
    double t[4], q[4];
    mul(qz, qy, t);
    mul(t, qx, q);
    const double tx = 2 * q[1], ty = 2 * q[2], tz = 2 * q[3];
    const double twx = tx * q[0], twy = ty * q[0], twz = tz * q[0];
    const double txx = tx * q[1], txy = ty * q[1], txz = tz * q[1];
    const double tyy = ty * q[2], tyz = tz * q[2], tzz = tz * q[3];
    const double R[9] = {1 - (tyy + tzz), txy - twz,       txz + twy,
                         txy + twz,       1 - (txx + tzz), tyz - twx,
                         txz - twy,       tyz + twx,       1 - (txx + tyy)};
    for (int a = 0; a < 3; ++a) {
        for (int b = 0; b < 3; ++b) U[4 * a + b] = R[3 * a + b];
        U[4 * a + 3] = x[3 + a];
        U[12 + a] = 0.0;
    }
    U[15] = 1.0;
}

void pass_update(const PassResult& pr, double* T) {
    if (pr.count == 0) return;  // Open3D returns the identity without correspondences
    double A[36], b[6], x[6], U[16], out[16];
    int k = 0;
    for (int a = 0; a < 6; ++a)
        for (int c = a; c < 6; ++c) {
            A[6 * a + c] = pr.JTJ[k];
            A[6 * c + a] = pr.JTJ[k];
            ++k;
        }
    for (int a = 0; a < 6; ++a) b[a] = -pr.JTr[a];
    ldlt_solve(A, b, x);
    vec6_to_matrix(x, U);
    for (int a = 0; a < 4; ++a)
        for (int c = 0; c < 4; ++c) {
            double s = 0.0;
            for (int m = 0; m < 4; ++m) s += U[4 * a + m] * T[4 * m + c];
            out[4 * a + c] = s;
        }
    std::copy(out, out + 16, T);
}

// The pose change between two transforms: translation (m) and rotation angle (rad).
void pose_step(const double* Ta, const double* Tb, double& dt, double& dr) {
    const double dx = Ta[3] - Tb[3], dy = Ta[7] - Tb[7], dz = Ta[11] - Tb[11];
    dt = std::sqrt(dx * dx + dy * dy + dz * dz);
    double tr = 0.0;  // trace of Ra^T Rb
    for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) tr += Ta[4 * a + b] * Tb[4 * a + b];
    dr = std::acos(std::max(-1.0, std::min(1.0, 0.5 * (tr - 1.0))));
}

}  // namespace

extern "C" {

// n trials of point-to-plane ICP, each exactly Open3D's RegistrationICP loop (with
// coarse_stride >= 2, after a coarse phase; see the top of this file).
// T_init, T_out: (n, 4, 4) row-major. stats: [passes, searches, point visits, coarse restarts].
void ncg_icp(const NcgGrid* grid, const double* S, int64_t N, const double* T_init, int64_t n,
             double r, int max_it, double rel_fit, double rel_rmse, int reuse, int n_threads,
             int coarse_stride, double* T_out, double* fitness, double* rmse, int32_t* iterations,
             int64_t* stats) {
    int64_t passes = 0, searches = 0, coarse_passes = 0, restarts = 0;
    std::vector<double> Sc;  // every coarse_stride-th scan point
    if (coarse_stride >= 2)
        for (int64_t i = 0; i < N; i += coarse_stride) Sc.insert(Sc.end(), S + 3 * i, S + 3 * i + 3);
    const int64_t Nc = int64_t(Sc.size() / 3);
    const bool coarse = Nc > 0;
#ifdef _OPENMP
    if (n_threads <= 0) n_threads = omp_get_max_threads();
#endif
#pragma omp parallel num_threads(n_threads) reduction(+ : passes, searches, coarse_passes, restarts)
    {
        TrialBuffers buf;
        TrialBuffers basin;  // the buffers as the thread's previous trial left them
        TrialBuffers cbuf;   // the coarse phase's own
        bool fresh = true;   // no search has filled this thread's buffers yet
        bool cfresh = true;
        buf.anchor.resize(3 * N);
        buf.slack.resize(N);
        buf.nn.resize(N);
        cbuf.anchor.resize(3 * Nc);
        cbuf.slack.resize(Nc);
        cbuf.nn.resize(Nc);
        auto fit = [&](const PassResult& p) { return N ? double(p.count) / double(N) : 0.0; };
        auto rms = [](const PassResult& p) {
            return p.count ? std::sqrt(p.err2 / double(p.count)) : 0.0;
        };
#pragma omp for schedule(dynamic, 1)
        for (int64_t t = 0; t < n; ++t) {
            double T[16];
            std::copy(T_init + 16 * t, T_init + 16 * t + 16, T);
            PassResult pr;
            int it = 0;
            // Open3D's loop from T, at most max_it updates; true if it converged.
            auto open3d_loop = [&]() {
                if (reuse && !fresh) {
                    if (basin.nn.empty())
                        basin = buf;
                    else
                        std::swap(buf, basin);  // this trial searches into the older buffers
                }
                const TrialBuffers* bp = basin.nn.empty() ? nullptr : &basin;
                icp_pass(*grid, S, N, T, r, reuse != 0, fresh, buf, bp, pr, searches);
                fresh = false;
                ++passes;
                it = 0;
                for (int i = 0; i < max_it; ++i) {
                    pass_update(pr, T);
                    it = i + 1;
                    const double f0 = fit(pr), e0 = rms(pr);
                    icp_pass(*grid, S, N, T, r, reuse != 0, false, buf, bp, pr, searches);
                    ++passes;
                    if (std::abs(f0 - fit(pr)) < rel_fit && std::abs(e0 - rms(pr)) < rel_rmse)
                        return true;
                }
                return false;
            };
            bool settled = !coarse;
            if (coarse) {
                PassResult pc;
                icp_pass(*grid, Sc.data(), Nc, T, r, reuse != 0, cfresh, cbuf, nullptr, pc,
                         searches);
                cfresh = false;
                ++coarse_passes;
                for (int i = 0; i < max_it && !settled; ++i) {
                    double Tp[16];
                    std::copy(T, T + 16, Tp);
                    pass_update(pc, T);
                    double dt, dr;
                    pose_step(Tp, T, dt, dr);
                    settled = dt < kCoarseExitM && dr < kCoarseExitRad;
                    if (!settled) {
                        icp_pass(*grid, Sc.data(), Nc, T, r, reuse != 0, false, cbuf, nullptr, pc,
                                 searches);
                        ++coarse_passes;
                    }
                }
            }
            if (!settled || (!open3d_loop() && coarse)) {
                // Open3D stops this trial at its cap while it still moves: its own loop, from
                // the start.
                ++restarts;
                std::copy(T_init + 16 * t, T_init + 16 * t + 16, T);
                open3d_loop();
            }
            std::copy(T, T + 16, T_out + 16 * t);
            fitness[t] = fit(pr);
            rmse[t] = rms(pr);
            iterations[t] = it;
        }
    }
    stats[0] = passes;
    stats[1] = searches;
    stats[2] = passes * N + coarse_passes * Nc;
    stats[3] = restarts;
}

}  // extern "C"
