/* Condensed Gauss-Newton QP of the NMPC for the ARMv4T instruction count (bench/bench_mpc.py --nxt).
 *
 * Dense float kernels of one RTI step after the sensitivities: state sensitivities
 * G[k][j] = dX_k/dU_j from A_k = dF/dx, B_k = dF/du (X_{k+1} = A_k X_k + B_k U_k), the condensed
 * Hessian H = R + sum_k G_k' Q G_k (terminal weight on k = N), its gradient, a Cholesky
 * factorisation and the two triangular solves: the Newton step of the equality-constrained
 * QP.  An active-set QP repeats the factorisation (or an O(n^2) update) per active-set change;
 * the bench scales nh_mpc_factor_solve by that count.  H is left holding its Cholesky factor.  No bounds handling, no allocation: static arrays of size
 * NH_N (horizon), NX = 6, NU = 2. */
#ifndef NH_N
#define NH_N 20
#endif
#define NX 6
#define NU 2
#define NV (NH_N * NU)

static float G[NH_N + 1][NH_N][NX][NU];
static float H[NV][NV];
static float gvec[NV];

/* condensing: G, H and the gradient from the interval sensitivities (once per RTI step) */
int nh_mpc_condense(const float *A, const float *B, const float *q, const float *r, const float *e)
{
    int k, j, i, l, m, c;
    /* sensitivities: G[k+1][j] = A_k G[k][j] (j < k), G[k+1][k] = B_k */
    for (k = 0; k < NH_N; k++) {
        const float *Ak = A + k * NX * NX, *Bk = B + k * NX * NU;
        for (j = 0; j < k; j++)
            for (i = 0; i < NX; i++)
                for (c = 0; c < NU; c++) {
                    float s = 0.0F;
                    for (l = 0; l < NX; l++) s += Ak[i * NX + l] * G[k][j][l][c];
                    G[k + 1][j][i][c] = s;
                }
        for (i = 0; i < NX; i++)
            for (c = 0; c < NU; c++) G[k + 1][k][i][c] = Bk[i * NU + c];
    }
    /* H = diag(r) + sum_k G_k' diag(q_k) G_k ; grad = sum_k G_k' diag(q_k) e_k */
    for (i = 0; i < NV; i++) {
        gvec[i] = 0.0F;
        for (j = 0; j < NV; j++) H[i][j] = (i == j) ? r[i % NU] : 0.0F;
    }
    for (k = 1; k <= NH_N; k++) {
        const float *qk = q + (k == NH_N ? NX : 0);
        for (j = 0; j < k; j++)
            for (c = 0; c < NU; c++) {
                for (l = 0; l < NX; l++) gvec[j * NU + c] += G[k][j][l][c] * qk[l] * e[k * NX + l];
                for (m = 0; m <= j; m++)
                    for (i = 0; i < NU; i++) {
                        float s = 0.0F;
                        for (l = 0; l < NX; l++) s += G[k][j][l][c] * qk[l] * G[k][m][l][i];
                        H[j * NU + c][m * NU + i] += s;
                    }
            }
    }
    return 0;
}

/* Cholesky H = L L' (lower triangle, in place) and du = -H^-1 grad (once per active-set change) */
int nh_mpc_factor_solve(float *du)
{
    int j, i, l;
    for (j = 0; j < NV; j++) {
        float d = H[j][j];
        for (l = 0; l < j; l++) d -= H[j][l] * H[j][l];
        if (!(d > 0.0F)) return 1;
        d = __builtin_sqrtf(d);
        H[j][j] = d;
        for (i = j + 1; i < NV; i++) {
            float s = H[i][j];
            for (l = 0; l < j; l++) s -= H[i][l] * H[j][l];
            H[i][j] = s / d;
        }
    }
    /* L y = -grad, L' du = y */
    for (i = 0; i < NV; i++) {
        float s = -gvec[i];
        for (l = 0; l < i; l++) s -= H[i][l] * du[l];
        du[i] = s / H[i][i];
    }
    for (i = NV - 1; i >= 0; i--) {
        float s = du[i];
        for (l = i + 1; l < NV; l++) s -= H[l][i] * du[l];
        du[i] = s / H[i][i];
    }
    return 0;
}
