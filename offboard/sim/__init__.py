"""In-process simulations of the thesis without a vehicle link: ``rigidbody`` runs chapter 5's
rigid body (J = diag(1, 2, 3)) under every controller variant, with the indices of Eq. (5.3) and
the CSV and figures of the chapter.
"""
