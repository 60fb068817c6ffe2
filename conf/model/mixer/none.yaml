# Cross graph mixer, update type "none" (paper Table 3): no cross message: image and object graphs updated on their own (self updates only).
update_type: none
L: 2                        # message-passing steps (the paper's 2)
rank: 4                     # basis matrices of the edge network B(e_vw) (docs/model.md)
hidden_dim: null            # MLP width (null: model.dim)
