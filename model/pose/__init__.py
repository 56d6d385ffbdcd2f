"""From network outputs to poses: instance clustering, keypoint voting, least-squares fitting, ICP,
predict."""
