# Cross graph mixer, update type "cross" (paper Table 3): both directions (TSGM).
update_type: cross
L: 2                        # message-passing steps (the paper's 2)
rank: 4                     # basis matrices of the edge network B(e_vw) (docs/model.md)
hidden_dim: null            # MLP width (null: model.dim)
