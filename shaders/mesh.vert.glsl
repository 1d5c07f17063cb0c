#version 330 core
// A lit triangle mesh: position, normal and colour per vertex, one model and view-projection matrix.
uniform mat4 u_model;
uniform mat4 u_view_proj;
in vec3 in_position;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
out vec3 v_world;
void main() {
    vec4 world = u_model * vec4(in_position, 1.0);
    v_world = world.xyz;
    v_color = in_color;
    // Models are rigid (rotation + translation), so the upper 3x3 transforms normals too.
    v_normal = mat3(u_model) * in_normal;
    gl_Position = u_view_proj * world;
}
