"""Differentiable SMPL-like body models (LBS, smplx-compatible calls), model files, the bundled open Anny
model, marker sets, AMASS-layout motion files and animated exports (.pc2, .glb)."""
from shellfit.body.model import BodyModel, BodyOutput, RestShape, DEFAULT_MODEL_PATH, load_body_model
from shellfit.body.io import save_body_model, read_model_arrays, validate_model_arrays
from shellfit.body.pose import POSE_REPRS
from shellfit.body.amass import AmassMotion, save_amass, load_amass
from shellfit.body.export import PointCache, write_pc2, read_pc2, write_gltf_animation, read_gltf_animation, export_animation
from shellfit.body.lbs import (KinematicTree, build_kinematic_tree, blend_shapes, forward_kinematics, skinning_transforms,
                               linear_blend_skinning, linear_blend_skinning_sparse, dual_quaternion_skinning)
from shellfit.body.rotations import (axis_angle_to_matrix, matrix_to_axis_angle, rot6d_to_matrix, matrix_to_rot6d,
                                     special_procrustes)
from shellfit.body.anny import phenotype_to_betas, anny_pose_to_local, local_to_anny_pose

__all__ = [
    # model, files
    "BodyModel", "BodyOutput", "RestShape", "DEFAULT_MODEL_PATH", "load_body_model", "save_body_model",
    "read_model_arrays", "validate_model_arrays", "POSE_REPRS",
    # motion files and animated exports
    "AmassMotion", "save_amass", "load_amass", "PointCache", "write_pc2", "read_pc2", "write_gltf_animation",
    "read_gltf_animation", "export_animation",
    # kinematics and skinning
    "KinematicTree", "build_kinematic_tree", "blend_shapes", "forward_kinematics", "skinning_transforms",
    "linear_blend_skinning", "linear_blend_skinning_sparse", "dual_quaternion_skinning",
    # rotations
    "axis_angle_to_matrix", "matrix_to_axis_angle", "rot6d_to_matrix", "matrix_to_rot6d", "special_procrustes",
    # the Anny parameterisation
    "phenotype_to_betas", "anny_pose_to_local", "local_to_anny_pose",
]
