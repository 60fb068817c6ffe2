# Cross graph mixer, update type "visual" (paper Table 3): objects -> image nodes only (image states see objects; object states never see images).
update_type: visual
L: 2                        # message-passing steps (the paper's 2)
rank: 4                     # basis matrices of the edge network B(e_vw) (docs/model.md)
hidden_dim: null            # MLP width (null: model.dim)
