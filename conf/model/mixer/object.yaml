# Cross graph mixer, update type "object" (paper Table 3): image nodes -> objects only (object states see images; image states never see objects).
update_type: object
L: 2                        # message-passing steps (the paper's 2)
rank: 4                     # basis matrices of the edge network B(e_vw) (docs/model.md)
hidden_dim: null            # MLP width (null: model.dim)
