"""The four training stages of IA-MAPPO, one module each: teacher, distill, imitate, finetune."""
