/* One step of Algorithm 1 (Kim et al., CoRL 2022) for B environments, fused into one C call.
 *
 * This is the "native" backend of tsgm.memory.GraphBuilder (see graph.py for the rules and the
 * choices where the paper is ambiguous; docs/memory.md for why it exists). It applies exactly
 * the rules of the torch path, GraphBuilder._step, env by env, on the same padded state
 * tensors, in place. Two inputs are computed by torch before the call, with the torch path's own
 * ops, so that they are identical in both backends: the L2-normalised image features f (B, Di)
 * and their cosines to the stored image nodes, sims (B, N). Everything else -- sorting and
 * normalising the detections, the candidate search, CO, the object matching, capacity, the
 * writes -- is done here. The only numerical difference from the torch path is the summation
 * order of the object cosines (a Do-long dot product here, a bmm there).
 *
 * Ties are broken as the torch path breaks them: the first maximum in pool order for the object
 * matching, the lowest index for the LRU victims. Ties in image similarity (which torch.topk
 * leaves unspecified) go to the lower node index.
 *
 * Plain C11 with no dependency but libm, loaded through ctypes (tsgm/memory/native/__init__.py),
 * either built at install time as an extension of the package or compiled on first use. The
 * structs below mirror the ctypes Structures there: change both together and bump
 * TSGM_GRAPH_ABI; tsgm_graph_layout lets the loader check that they agree.
 */
#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define TSGM_GRAPH_ABI 2
#define NUM_STATS 7 /* columns of GraphState.stats, in the order of tsgm.memory.Stat */
#define BIG INT64_MAX

enum { STAT_DROPPED_IMG, STAT_DROPPED_OBJ, STAT_EVICTED_IMG, STAT_EVICTED_OBJ,
       STAT_DROPPED_DET, STAT_TRUNC_CAND, STAT_TRUNC_NB };
enum { EV_INACTIVE = 0, EV_STAY = 1, EV_LOCALIZED = 2, EV_NEW_NODE = 3, EV_DROPPED = 4 };
enum { FEATURE_ALWAYS = 0, FEATURE_OTHER = 1, FEATURE_NEVER = 2 };

typedef struct {
    int64_t B, N, M, Kn, Di, Do, K;  /* K: detection slots of this step's input */
    float tau_i, tau_o;
    double tau_co;
    int32_t co_memory;               /* co_mode == "memory" */
    int32_t co_in_double;            /* CO compared in float64 (torch's default dtype) */
    int32_t empty_co_passes;
    int32_t neighbor_hops;
    int64_t num_candidates, max_neighbor_nodes;
    int32_t connect_matched_objects, relocalize_updates_current, replace_lru;
    int32_t feature_update;          /* FEATURE_* */
} Config;

typedef struct {
    float *image_features;       /* (B, N, Di) */
    uint8_t *image_mask;         /* (B, N) bool */
    int64_t *image_created;      /* (B, N) */
    int64_t *image_last_visit;   /* (B, N) */
    uint8_t *A_im;               /* (B, N, N) bool */
    int64_t *node_objects;       /* (B, N, Kn) */
    float *object_features;      /* (B, M, Do) */
    int64_t *object_categories;  /* (B, M) */
    float *object_scores;        /* (B, M) */
    uint8_t *object_mask;        /* (B, M) bool */
    int64_t *object_last_seen;   /* (B, M) */
    int64_t *current_node;       /* (B,) */
    int64_t *step;               /* (B,) */
    int64_t *stats;              /* (B, NUM_STATS) */
} State;

typedef struct {
    const float *f;              /* (B, Di) normalised image features */
    const float *sims;           /* (B, N) cosines of f to the stored image features */
    const float *det_features;   /* (B, K, Do) raw detection features */
    const int64_t *det_categories;
    const float *det_scores;     /* (B, K) */
    const uint8_t *det_mask;     /* (B, K) bool */
    const uint8_t *active;       /* (B,) bool, or NULL: every env active */
} Inputs;

/* Scratch space for one env, sized once per call. */
typedef struct {
    int64_t *order;      /* K: detection indices, sorted */
    float *det_f;        /* Kn * Do: the kept detections' normalised features */
    int64_t *det_c;      /* Kn */
    float *det_s;        /* Kn */
    uint8_t *det_hit;    /* Kn: CO bookkeeping */
    int64_t *cand;       /* num_candidates */
    double *cand_sim;    /* num_candidates */
    uint8_t *seen;       /* M: co_mode "memory" */
    int64_t *pool;       /* (1 + max_neighbor_nodes) * Kn */
    int64_t *nb;         /* max_neighbor_nodes */
    double *nb_visit;    /* max_neighbor_nodes */
    int64_t *obj_id;     /* Kn: matched object or -1 */
    int64_t *oslot;      /* Kn */
    uint8_t *flags;      /* Kn: bit 0 matched, 1 winner, 2 replace, 3 new, 4 fits, 5 evict */
    int64_t *victims;    /* min(width, M) */
    double *vkey;        /* min(width, M): minus the LRU keys */
    int64_t *key;        /* M */
    uint8_t *gone;       /* M */
} Scratch;

enum { F_MATCHED = 1, F_WINNER = 2, F_REPLACE = 4, F_NEW = 8, F_FITS = 16, F_EVICT = 32 };

int32_t tsgm_graph_abi(void) { return TSGM_GRAPH_ABI; }

/* The layout the ctypes side must mirror, checked on load (tsgm.memory.native.check_layout):
 * sizeof(Config), then offsetof each Config field in declaration order, then sizeof(State) and
 * sizeof(Inputs) (all their fields are pointers). Writes at most n values; returns how many
 * there are. */
#define TSGM_CONFIG_OFFSETS(X) X(B) X(N) X(M) X(Kn) X(Di) X(Do) X(K) X(tau_i) X(tau_o) \
    X(tau_co) X(co_memory) X(co_in_double) X(empty_co_passes) X(neighbor_hops) \
    X(num_candidates) X(max_neighbor_nodes) X(connect_matched_objects) \
    X(relocalize_updates_current) X(replace_lru) X(feature_update)
int64_t tsgm_graph_layout(int64_t *out, int64_t n) {
    int64_t v[32], k = 0;
    v[k++] = (int64_t)sizeof(Config);
#define X(field) v[k++] = (int64_t)offsetof(Config, field);
    TSGM_CONFIG_OFFSETS(X)
#undef X
    v[k++] = (int64_t)sizeof(State);
    v[k++] = (int64_t)sizeof(Inputs);
    for (int64_t i = 0; i < k && i < n; i++) out[i] = v[i];
    return k;
}

/* Offer (key, id) to the `cap` largest keys kept so far in keys / ids, largest first, *n of
 * them. Among equal keys the one offered first stays first -- offered in slot order, that is
 * the lowest index, as the torch step breaks ties. Keys here are float32 similarities and
 * int64 step counts (exact in a double below 2^53). */
static void keep_largest(double *keys, int64_t *ids, int64_t *n, int64_t cap, double key,
                         int64_t id) {
    if (*n == cap && key <= keys[cap - 1]) return;
    int64_t j = *n < cap ? (*n)++ : cap - 1;
    while (j > 0 && keys[j - 1] < key) {
        keys[j] = keys[j - 1];
        ids[j] = ids[j - 1];
        j--;
    }
    keys[j] = key;
    ids[j] = id;
}

static float dot(const float *a, const float *b, int64_t n) {
    /* eight partial sums: vectorisable without -ffast-math */
    float acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
    int64_t i = 0;
    for (; i + 8 <= n; i += 8)
        for (int j = 0; j < 8; j++) acc[j] += a[i + j] * b[i + j];
    float s = ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for (; i < n; i++) s += a[i] * b[i];
    return s;
}

/* Common-object ratio CO(x_m, x_t) > co_threshold for image node m (see GraphBuilder). */
static int passes_co(const Config *c, const State *s, int64_t b, int64_t m, int64_t nd,
                     const Scratch *w, int64_t n_seen) {
    const int64_t Kn = c->Kn, M = c->M, Do = c->Do;
    const int64_t *ids = s->node_objects + (b * c->N + m) * Kn;
    const int64_t *ocat = s->object_categories + b * M;
    const float *of = s->object_features + b * M * Do;
    int64_t n_m = 0, inter = 0, uni;
    if (c->co_memory) {
        for (int64_t j = 0; j < Kn; j++) {
            if (ids[j] < 0) continue;
            n_m++;
            inter += w->seen[ids[j]];
        }
        uni = n_m + n_seen - inter;
    } else {
        memset(w->det_hit, 0, (size_t)nd);
        for (int64_t j = 0; j < Kn; j++) {
            const int64_t o = ids[j];
            if (o < 0) continue;
            n_m++;
            int any = 0;
            for (int64_t i = 0; i < nd; i++) {
                if (w->det_c[i] == ocat[o] && dot(w->det_f + i * Do, of + o * Do, Do) >= c->tau_o) {
                    any = 1;
                    w->det_hit[i] = 1;
                }
            }
            inter += any;
        }
        int64_t unmatched = 0;
        for (int64_t i = 0; i < nd; i++) unmatched += !w->det_hit[i];
        uni = n_m + unmatched;
    }
    if (c->empty_co_passes && uni == 0) return 1.0 > c->tau_co;
    const int64_t denom = uni > 0 ? uni : 1;  /* union 0 means inter 0: 0 / 1 fails the gate */
    if (c->co_in_double) return (double)inter / (double)denom > c->tau_co;
    return (float)inter / (float)denom > (float)c->tau_co;
}

/* replace_lru for objects: overflowing new detections take the slots of the objects seen
 * longest ago (never one matched this step); those leave every image node's list. */
static int64_t evict_objects(const Config *c, State *s, int64_t b, int64_t nd, int64_t width,
                             Scratch *w) {
    const int64_t M = c->M, Kn = c->Kn, N = c->N;
    const uint8_t *omask = s->object_mask + b * M;
    const int64_t *seen_at = s->object_last_seen + b * M;
    for (int64_t o = 0; o < M; o++) w->key[o] = omask[o] ? seen_at[o] * M + o : BIG;
    for (int64_t i = 0; i < nd; i++)
        if (w->flags[i] & F_MATCHED) w->key[w->obj_id[i]] = BIG;
    /* the kk smallest keys, ascending (keys are unique below BIG) */
    const int64_t kk = width < M ? width : M;
    int64_t n_sel = 0;
    for (int64_t o = 0; o < M; o++)  /* the largest negated keys */
        keep_largest(w->vkey, w->victims, &n_sel, kk, -(double)w->key[o], o);
    int64_t n_evicted = 0;
    memset(w->gone, 0, (size_t)M);
    for (int64_t i = 0; i < nd; i++) {
        if (!(w->flags[i] & F_NEW) || (w->flags[i] & F_FITS)) continue;
        int64_t r = w->oslot[i] - M;  /* rank among this step's overflowing objects */
        if (r < 0) r = 0;
        if (r > kk - 1) r = kk - 1;
        if (w->key[w->victims[r]] == BIG) continue;  /* nothing left to evict */
        w->oslot[i] = w->victims[r];
        w->flags[i] |= F_EVICT | F_FITS;
        w->gone[w->oslot[i]] = 1;
        n_evicted++;
    }
    if (n_evicted) {  /* remove the evicted objects from every node's list, keeping it packed */
        int64_t *no = s->node_objects + b * N * Kn;
        for (int64_t n = 0; n < N; n++) {
            int64_t *row = no + n * Kn, out = 0;
            for (int64_t j = 0; j < Kn; j++)
                if (row[j] >= 0 && !w->gone[row[j]]) row[out++] = row[j];
            for (; out < Kn; out++) row[out] = -1;
        }
    }
    return n_evicted;
}

/* Match / add the nd detections of env b, which adds image node `slot`; writes the objects
 * and the new node's object list. */
static void process_objects(const Config *c, State *s, int64_t b, int64_t last0, int64_t slot,
                            int64_t t, int64_t nd, int64_t width, Scratch *w, int64_t *st) {
    const int64_t N = c->N, M = c->M, Kn = c->Kn, Do = c->Do;
    const int64_t *no = s->node_objects + b * N * Kn;
    float *of = s->object_features + b * M * Do;
    int64_t *ocat = s->object_categories + b * M;
    float *oscore = s->object_scores + b * M;
    uint8_t *omask = s->object_mask + b * M;
    int64_t *oseen = s->object_last_seen + b * M;

    /* O_l: the objects of l, then of its image neighbours, most recently visited first */
    int64_t n_pool_nodes = 0, P = 0;
    for (int64_t j = 0; j < Kn; j++) w->pool[P++] = no[last0 * Kn + j];
    if (c->neighbor_hops == 1 && c->max_neighbor_nodes > 0) {
        const uint8_t *row = s->A_im + (b * N + last0) * N;
        const int64_t *visit = s->image_last_visit + b * N;
        const int64_t H = c->max_neighbor_nodes;
        int64_t degree = 0;
        for (int64_t n = 0; n < N; n++) {
            if (!row[n]) continue;
            degree++;
            if (visit[n] < 0) continue;  /* never visited: the torch path skips it as well */
            keep_largest(w->nb_visit, w->nb, &n_pool_nodes, H, (double)visit[n], n);
        }
        if (degree > H) st[STAT_TRUNC_NB] += 1;
        for (int64_t h = 0; h < n_pool_nodes; h++)
            for (int64_t j = 0; j < Kn; j++) w->pool[P++] = no[w->nb[h] * Kn + j];
    }

    /* each detection's most similar object of O_l among those of its category (the first
     * maximum in pool order), a match if that cosine reaches tau_o */
    for (int64_t i = 0; i < nd; i++) {
        float best_cos = -INFINITY;
        int64_t best = -1;
        for (int64_t p = 0; p < P; p++) {
            const int64_t o = w->pool[p];
            if (o < 0 || ocat[o] != w->det_c[i]) continue;
            const float cs = dot(w->det_f + i * Do, of + o * Do, Do);
            if (cs > best_cos) {
                best_cos = cs;
                best = o;
            }
        }
        w->flags[i] = 0;
        w->obj_id[i] = -1;
        if (best >= 0 && best_cos >= c->tau_o) {
            w->flags[i] |= F_MATCHED;
            w->obj_id[i] = best;
        }
    }
    int64_t n_obj = 0;
    for (int64_t o = 0; o < M; o++) n_obj += omask[o];
    int64_t n_new = 0, any_overflow = 0;
    for (int64_t i = 0; i < nd; i++) {
        if (w->flags[i] & F_MATCHED) {
            int dup = 0;  /* several detections of one object: the first (best score) wins */
            for (int64_t j = 0; j < i && !dup; j++) dup = w->obj_id[j] == w->obj_id[i];
            if (!dup) {
                w->flags[i] |= F_WINNER;
                if (w->det_s[i] > oscore[w->obj_id[i]]) w->flags[i] |= F_REPLACE;
            }
        } else {
            w->flags[i] |= F_NEW;  /* new objects take the next free slots, best score first */
            w->oslot[i] = n_obj + n_new++;
            if (w->oslot[i] < M) w->flags[i] |= F_FITS;
            else any_overflow = 1;
        }
    }
    if (c->replace_lru && any_overflow)
        st[STAT_EVICTED_OBJ] += evict_objects(c, s, b, nd, width, w);

    /* writes (all reads above saw the memory as it was at the start of the step) */
    int64_t *new_row = s->node_objects + (b * N + slot) * Kn;
    int64_t n_row = 0;
    for (int64_t i = 0; i < nd; i++) {
        const uint8_t fl = w->flags[i];
        const int new_ok = (fl & F_NEW) && (fl & F_FITS);
        if ((fl & F_NEW) && !(fl & F_FITS)) st[STAT_DROPPED_OBJ] += 1;
        if (!(fl & F_MATCHED) && !new_ok) continue;
        const int64_t o = (fl & F_MATCHED) ? w->obj_id[i] : w->oslot[i];
        if ((fl & F_REPLACE) || new_ok) {
            memcpy(of + o * Do, w->det_f + i * Do, (size_t)Do * sizeof(float));
            oscore[o] = w->det_s[i];
            ocat[o] = w->det_c[i];
            omask[o] = 1;
        }
        oseen[o] = t;
        if (new_ok || (c->connect_matched_objects && (fl & F_WINNER))) new_row[n_row++] = o;
    }
    for (int64_t j = n_row; j < Kn; j++) new_row[j] = -1;
}

/* Stable sort of the detection indices, valid ones first by score (highest first); returns
 * how many valid ones there are. */
static int64_t sort_detections(const Inputs *in, int64_t b, int64_t K, int64_t *order) {
    const uint8_t *m = in->det_mask + b * K;
    const float *sc = in->det_scores + b * K;
    int64_t n = 0;
    for (int64_t k = 0; k < K; k++) {
        if (!m[k]) continue;
        int64_t j = n++;
        while (j > 0 && sc[order[j - 1]] < sc[k]) {
            order[j] = order[j - 1];
            j--;
        }
        order[j] = k;
    }
    return n;
}

static void env_step(const Config *c, State *s, const Inputs *in, int64_t b, int64_t width,
                     Scratch *w, int64_t *event) {
    const int64_t N = c->N, Di = c->Di, Do = c->Do, K = c->K, Kn = c->Kn;
    int64_t *st = s->stats + b * NUM_STATS;
    const int64_t t = s->step[b], last = s->current_node[b];
    const int64_t last0 = last < 0 ? 0 : last;
    const uint8_t *imask = s->image_mask + b * N;
    const float *sim = in->sims + b * N;

    /* this step's detections: sorted, at most Kn, normalised */
    const int64_t n_valid = sort_detections(in, b, K, w->order);
    const int64_t nd = n_valid < Kn ? n_valid : Kn;
    st[STAT_DROPPED_DET] += n_valid - nd;
    for (int64_t i = 0; i < nd; i++) {
        const int64_t k = w->order[i];
        const float *x = in->det_features + (b * K + k) * Do;
        double sq = 0;
        for (int64_t d = 0; d < Do; d++) sq += (double)x[d] * x[d];
        float norm = (float)sqrt(sq);
        if (norm < 1e-12f) norm = 1e-12f;
        for (int64_t d = 0; d < Do; d++) w->det_f[i * Do + d] = x[d] / norm;
        w->det_c[i] = in->det_categories[b * K + k];
        w->det_s[i] = in->det_scores[b * K + k];
    }

    /* 1. localisation: the most similar of the top num_candidates nodes at sim >= tau_i that
     * passes CO */
    int64_t n_img = 0, n_sim = 0, C = 0;
    const int64_t nc = c->num_candidates;
    for (int64_t n = 0; n < N; n++) {
        if (!imask[n]) continue;
        n_img++;
        const float x = sim[n];
        if (!(x >= c->tau_i)) continue;
        n_sim++;
        keep_largest(w->cand_sim, w->cand, &C, nc, x, n);
    }
    int has_loc = 0;
    int64_t loc_node = last0;
    if (C > 0) {
        int64_t n_seen = 0;
        if (c->co_memory) {  /* O(x_t): the memory objects some detection matches */
            const int64_t M = c->M;
            const uint8_t *omask = s->object_mask + b * M;
            const int64_t *ocat = s->object_categories + b * M;
            const float *of = s->object_features + b * M * Do;
            for (int64_t o = 0; o < M; o++) {
                w->seen[o] = 0;
                if (!omask[o]) continue;
                for (int64_t i = 0; i < nd && !w->seen[o]; i++)
                    w->seen[o] = w->det_c[i] == ocat[o] &&
                                 dot(w->det_f + i * Do, of + o * Do, Do) >= c->tau_o;
                n_seen += w->seen[o];
            }
        }
        for (int64_t j = 0; j < C && !has_loc; j++) {
            if (passes_co(c, s, b, w->cand[j], nd, w, n_seen)) {
                has_loc = 1;
                loc_node = w->cand[j];
            }
        }
    }
    if (!has_loc && nc < N && n_sim > nc) st[STAT_TRUNC_CAND] += 1;

    /* 2. a new node when the view is not similar to l (or the graph is empty) */
    const int new_place = n_img == 0 || sim[last0] <= c->tau_i;
    const int is_new = !has_loc && new_place;
    const int stay = !has_loc && !new_place;
    int64_t slot = n_img < N ? n_img : N - 1;
    int dropped = is_new && n_img >= N;
    if (c->replace_lru && dropped) {  /* the node visited longest ago, never l */
        const int64_t *visit = s->image_last_visit + b * N;
        int64_t vkey = BIG, victim = 0;
        for (int64_t n = 0; n < N; n++) {
            const int64_t k = (imask[n] && n != last0) ? visit[n] : BIG;
            if (k < vkey) {
                vkey = k;
                victim = n;
            }
        }
        if (vkey < BIG) {
            dropped = 0;
            slot = victim;
            st[STAT_EVICTED_IMG] += 1;
            uint8_t *a = s->A_im + b * N * N;  /* the evicted node's edges go with it */
            memset(a + victim * N, 0, (size_t)N);
            for (int64_t n = 0; n < N; n++) a[n * N + victim] = 0;
        }
    }
    const int added = is_new && !dropped;
    if (dropped) st[STAT_DROPPED_IMG] += 1;
    if (added) {
        process_objects(c, s, b, last0, slot, t, nd, width, w, st);
        s->image_mask[b * N + slot] = 1;
        s->image_created[b * N + slot] = t;
    }

    /* image-node writes */
    const int write = has_loc || added;
    const int64_t target = added ? slot : loc_node;  /* l for STAY / DROPPED */
    const int moved = target != last0;
    int write_feature;
    if (c->feature_update == FEATURE_ALWAYS) write_feature = write;
    else if (c->feature_update == FEATURE_OTHER) write_feature = added || (has_loc && moved);
    else write_feature = added;
    if (write_feature)
        memcpy(s->image_features + (b * N + target) * Di, in->f + b * Di,
               (size_t)Di * sizeof(float));
    s->image_last_visit[b * N + target] = t;
    uint8_t *a = s->A_im + b * N * N;
    a[target * N + last0] = (uint8_t)moved;  /* on the diagonal (kept zero) when not moved */
    a[last0 * N + target] = (uint8_t)moved;
    if (c->relocalize_updates_current ? write : added) s->current_node[b] = target;
    s->step[b] = t + 1;
    *event = stay ? EV_STAY : has_loc ? EV_LOCALIZED : added ? EV_NEW_NODE : EV_DROPPED;
}

static int finite(float x) { return fabsf(x) <= FLT_MAX; } /* false for NaN and +-inf */

/* The first active env with a non-finite input, by input (0: the image feature, 1: a valid
 * detection's feature, 2: a valid detection's score), as GraphBuilder's own check orders them;
 * returns 0 and sets bad[0] = input, bad[1] = env, or returns 1 when all are finite. A NaN or
 * inf image feature leaves a NaN in its normalised f, which is what is checked here. */
static int inputs_finite(const Config *c, const Inputs *in, int64_t *bad) {
    const int64_t B = c->B, K = c->K, Di = c->Di, Do = c->Do;
    for (int which = 0; which < 3; which++) {
        for (int64_t b = 0; b < B; b++) {
            if (in->active && !in->active[b]) continue;
            int ok = 1;
            if (which == 0) {
                for (int64_t d = 0; d < Di && ok; d++) ok = finite(in->f[b * Di + d]);
            } else {
                for (int64_t k = 0; k < K && ok; k++) {
                    if (!in->det_mask[b * K + k]) continue;
                    if (which == 2) {
                        ok = finite(in->det_scores[b * K + k]);
                    } else {
                        const float *x = in->det_features + (b * K + k) * Do;
                        for (int64_t d = 0; d < Do && ok; d++) ok = finite(x[d]);
                    }
                }
            }
            if (!ok) {
                bad[0] = which;
                bad[1] = b;
                return 0;
            }
        }
    }
    return 1;
}

/* Apply one step to every env. Returns 0; -2 when an input of an active env is not finite
 * (bad: see inputs_finite); -1 when scratch memory cannot be allocated. The state is untouched
 * in both error cases. */
int32_t tsgm_graph_step(const Config *c, State *s, const Inputs *in, int64_t *events,
                        int64_t *bad) {
    const int64_t B = c->B, K = c->K, Kn = c->Kn, M = c->M, Do = c->Do;
    if (!inputs_finite(c, in, bad)) return -2;
    /* the torch path trims the detections to the widest valid set of the batch (inactive envs
     * included); the object LRU depends on it (its victim ranks are clamped to min(width, M)) */
    int64_t width = 1;
    for (int64_t b = 0; b < B; b++) {
        int64_t n = 0;
        for (int64_t k = 0; k < K; k++) n += in->det_mask[b * K + k] != 0;
        if (n > width) width = n;
    }
    if (width > Kn) width = Kn;
    const int64_t H = c->max_neighbor_nodes > 0 ? c->max_neighbor_nodes : 1;
    const int64_t kk = width < M ? width : M;
    Scratch w;
    enum { NUM_BLOCKS = 18 };
    void *blocks[NUM_BLOCKS];
    size_t sizes[NUM_BLOCKS] = {
        (size_t)(K > 0 ? K : 1) * sizeof(int64_t), (size_t)(Kn * Do) * sizeof(float),
        (size_t)Kn * sizeof(int64_t), (size_t)Kn * sizeof(float), (size_t)Kn,
        (size_t)c->num_candidates * sizeof(int64_t), (size_t)c->num_candidates * sizeof(double),
        (size_t)M, (size_t)((1 + H) * Kn) * sizeof(int64_t), (size_t)H * sizeof(int64_t),
        (size_t)H * sizeof(double), (size_t)Kn * sizeof(int64_t), (size_t)Kn * sizeof(int64_t),
        (size_t)Kn, (size_t)kk * sizeof(int64_t), (size_t)kk * sizeof(double),
        (size_t)M * sizeof(int64_t), (size_t)M,
    };
    for (int i = 0; i < NUM_BLOCKS; i++) {
        blocks[i] = malloc(sizes[i] > 0 ? sizes[i] : 1);
        if (!blocks[i]) {
            for (int j = 0; j < i; j++) free(blocks[j]);
            return -1;
        }
    }
    w.order = blocks[0]; w.det_f = blocks[1]; w.det_c = blocks[2]; w.det_s = blocks[3];
    w.det_hit = blocks[4]; w.cand = blocks[5]; w.cand_sim = blocks[6]; w.seen = blocks[7];
    w.pool = blocks[8]; w.nb = blocks[9]; w.nb_visit = blocks[10]; w.obj_id = blocks[11];
    w.oslot = blocks[12]; w.flags = blocks[13]; w.victims = blocks[14]; w.vkey = blocks[15];
    w.key = blocks[16]; w.gone = blocks[17];
    for (int64_t b = 0; b < B; b++) {
        if (in->active && !in->active[b]) {
            events[b] = EV_INACTIVE;
            continue;
        }
        env_step(c, s, in, b, width, &w, &events[b]);
    }
    for (int i = 0; i < NUM_BLOCKS; i++) free(blocks[i]);
    return 0;
}
