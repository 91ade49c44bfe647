"""Figures and the reproduction report (paper Figs. 3-10, Table 1 and the §4 numbers)."""
