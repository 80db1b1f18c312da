"""The joint-angle prior E_J at run time: the shipped mixtures and their files (``files``), their health check
(``health``) and Anny's shape prior (``shape``). The mixture's maths is ``energy.gmm``; fitting it on the corpus
is ``training.prior``.
"""
