"""Pure numerical kernels shared by several layers (docs/design.md section 2): each lives here
once, below every package that uses it. Imports nothing of ours."""
