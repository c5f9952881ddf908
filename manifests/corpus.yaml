# The embedded sample corpus: the 10 Indonesian test sentences of the lab's paper (Table 3),
# "recorded" by the project's synthetic actor. The takes are generated deterministically into
# build/sample/ at first use (python -m pipeline sample), with their ground truth beside them.
corpus: sample
sample: {dir: ../build/sample, sentences: 10, seed: 0}
sentences:
  - {id: S0001, text: "saya suka baju yang berwarna merah tua"}
  - {id: S0002, text: "boneka beruang di toko itu lucu sekali"}
  - {id: S0003, text: "sepatuku kotor belum aku cuci dari kemarin"}
  - {id: S0004, text: "jalan itu ramai sekali setiap pagi hari"}
  - {id: S0005, text: "lusa aku akan pergi ke rumah paman"}
  - {id: S0006, text: "besok saya pergi ke toko baju bersama ibu"}
  - {id: S0007, text: "toko itu buka mulai jam enam pagi"}
  - {id: S0008, text: "ibu menyirami bunga di halaman setiap sore"}
  - {id: S0009, text: "buanglah sampah di tempat yang telah disediakan"}
  - {id: S0010, text: "masakan nenek paling enak di rumah kami"}
takes:
  - {id: T001, c3d: ../build/sample/takes/T001.c3d, wav: ../build/sample/takes/T001.wav, sentences: [S0001]}
  - {id: T002, c3d: ../build/sample/takes/T002.c3d, wav: ../build/sample/takes/T002.wav, sentences: [S0002, S0003]}
  - {id: T003, c3d: ../build/sample/takes/T003.c3d, wav: ../build/sample/takes/T003.wav, sentences: [S0004, S0005, S0006]}
  - {id: T004, c3d: ../build/sample/takes/T004.c3d, wav: ../build/sample/takes/T004.wav, sentences: [S0007]}
  - {id: T005, c3d: ../build/sample/takes/T005.c3d, wav: ../build/sample/takes/T005.wav, sentences: [S0008, S0009]}
  - {id: T006, c3d: ../build/sample/takes/T006.c3d, wav: ../build/sample/takes/T006.wav, sentences: [S0010]}
markerset:
  labels: [HEAD_FL, HEAD_FR, HEAD_BL, HEAD_BR, BROW_L_IN, BROW_L_MID, BROW_L_OUT, BROW_R_IN, BROW_R_MID, BROW_R_OUT, ORB_UP_L, ORB_UP_R, LID_UP_L, LID_LO_L, LID_UP_R, LID_LO_R, EAR_L, EAR_R, ORB_LO_L, ORB_LO_R, NOSTRIL_L, NOSTRIL_R, PUFF_L, PUFF_R, MOUTH_CORNER_L, MOUTH_CORNER_R, LIP_UP_L, LIP_UP_R, LIP_LO_L, LIP_LO_R, JAW_L, JAW_R, NOSE_BRIDGE, NOSE_TIP, LIP_UP_MID, LIP_LO_MID, CHIN]
  head: [HEAD_FL, HEAD_FR, HEAD_BL, HEAD_BR]
characters: [human, tortoise, shrew, serpent, goose, ape]
output: {fps: 25, audio_rate: 16000, deformers: [skinning, blendshapes]}   # deformers: skinning, blendshapes or both (README "Blendshapes")
