# CNN: VehicleConvExtractor (Conv1d 32 k3 s3, Conv1d 32 k1, max-pool) + ego → 64 → n_actions
# (about 3.9k parameters for Agent2). n_filters and conv_impl are NetConfig's defaults.
name: cnn
hidden: [64]
