# FCNN: 27 → 512 → 512 → n_actions, ReLU (about 280k parameters).
name: fcnn
hidden: [512, 512]
